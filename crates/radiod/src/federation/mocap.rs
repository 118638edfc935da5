//! Mocap across hosts: a room's frames, published by the host that receives them and taken by
//! the hosts that fly vehicles in that room (`docs/federation.md`, "Mocap across hosts").
//!
//! ```text
//!  publishing host:  NatNet / VRPN / sim source ─▶ RoomTap ─▶ PoseRouter (its own vehicles)
//!                                                     └─try_send─▶ outbox (OUTBOX_FRAMES)
//!                    outbox ─▶ publisher task ─▶ radiod/<lab>/mocap/<room>/frame
//!                              (MocapFrame; real-time priority, express, drop on congestion)
//!  subscribing host: Zenoh callback ─try_send─▶ inbox (INBOX_SAMPLES) ─▶ inbox task:
//!                    decode, order, world → NED ─▶ PoseRouter, as a local source would
//! ```
//!
//! [`MocapLinks`] is made by the daemon before its mocap sources start (so each local source's
//! sink is a [`RoomTap`], and each `kind = "federation"` source is an inbox task with its own
//! [`MocapStats`]); the federation's Zenoh session connects both ends once it is open
//! ([`start`], feature `federation`). Without an enabled `[federation]` nothing here runs
//! and a local source's sink is the router itself.
//!
//! # Order
//! Frames are ordered by `(epoch_ns, sequence)` ([`FrameOrder`]): a frame not newer than the
//! newest one taken is dropped and counted ([`MocapStats::stale_frames`]); a jump in
//! `sequence` is counted as frames lost on the way ([`MocapStats::lost_frames`]). A newer
//! epoch (the publisher restarted, or another host took the room over) is taken at once; when
//! nothing has been taken for [`ORDER_RESET`], any frame is taken, so an older epoch's
//! publisher that is the only one left is followed again.
//!
//! # Queues and what happens when they are full
//! - Outbox, local source → publisher task: [`OUTBOX_FRAMES`] frames, `try_send`. Full (the
//!   publisher task is behind): the new frame is not published, counted per room
//!   ([`MocapPublishStats::outbox_full`], shown by Fleet.ListCfs); the local vehicles got it
//!   already. A source never
//!   waits for the network.
//! - Zenoh's transmission queue: real-time priority, express, congestion control *drop*: a
//!   subscriber that stops reading loses frames, the publisher never waits for it.
//! - Inbox, Zenoh callback → inbox task: [`INBOX_SAMPLES`] samples, `try_send`. Full: the
//!   new sample is dropped and counted ([`MocapStats::queue_drops`]); the callback never
//!   waits, so Zenoh's reception for this host's other keys goes on.
//!
//! # When the publisher vanishes
//! Frames stop; every vehicle of the room goes mocap-stale after its own `stale_after_ms`
//! and its session's stale handling acts (`safety.on_stale`), exactly as when a local
//! source's server goes quiet. The source counts as disconnected after [`SILENCE`]
//! without a frame.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::{Duration, SystemTime};

use prost::Message;
use radiod_api::v1 as pb;
use tokio::sync::{mpsc, watch};
use tokio::time::Instant;
use tokio_util::sync::CancellationToken;

use crate::config::{Config, FrameTransform, MocapKind};
use crate::mocap::net::{NedTransform, NetTuning, StatsKeeper};
use crate::mocap::{BodyPose, MocapError, MocapStats, PoseSink};

/// Frames waiting between the local sources and the publisher task.
pub const OUTBOX_FRAMES: usize = 16;
/// Samples waiting between a Zenoh callback and its inbox task.
pub const INBOX_SAMPLES: usize = 8;
/// A frame with more bodies than this is refused whole (a decode error).
pub const MAX_BODIES: usize = 1024;
/// A federation source counts as disconnected after this long without a frame.
pub const SILENCE: Duration = Duration::from_secs(1);
/// After this long without taking a frame, [`FrameOrder`] takes any frame again.
pub const ORDER_RESET: Duration = Duration::from_secs(1);
/// Ages (publisher's receive to here, and the source's own latency) are believed up to this;
/// beyond it the clocks disagree and the frame is taken as just captured.
const MAX_AGE: Duration = Duration::from_secs(1);

/// What [`FrameOrder::handle`] says of a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Order {
    /// Newer than every frame taken; `lost` frames of the same epoch were skipped.
    Take { lost: u64 },
    /// Not newer than the newest frame taken: drop it.
    Stale,
}

/// The newest `(epoch, sequence)` taken, with the time it was taken (pure; `now` passed in).
#[derive(Debug, Clone, Default)]
pub struct FrameOrder {
    newest: Option<((u64, u64), Duration)>,
}

impl FrameOrder {
    pub fn handle(&mut self, now: Duration, epoch: u64, sequence: u64) -> Order {
        let key = (epoch, sequence);
        let order = match self.newest {
            Some((n, at)) if key <= n && now.saturating_sub(at) < ORDER_RESET => Order::Stale,
            Some(((e, s), _)) if e == epoch && sequence > s => Order::Take {
                lost: sequence - s - 1,
            },
            _ => Order::Take { lost: 0 },
        };
        if matches!(order, Order::Take { .. }) {
            self.newest = Some((key, now));
        }
        order
    }
}

/// One frame of a local source, on its way to the publisher task.
// Read only by the publisher task, which needs Zenoh (feature `federation`); without it no
// RoomTap is made, since `[federation] enabled = true` is refused at start.
#[cfg_attr(not(feature = "federation"), allow(dead_code))]
#[derive(Debug)]
pub struct OutFrame {
    /// Index into [`MocapLinks::published_rooms`].
    room: usize,
    received: SystemTime,
    latency: Duration,
    poses: Vec<BodyPose>,
}

/// The publisher's counters, one set per room it publishes (shown by Fleet.ListCfs).
#[derive(Debug, Default)]
pub struct MocapPublishStats {
    /// Frames put.
    pub published: AtomicU64,
    /// Frames not published because the outbox was full.
    pub outbox_full: AtomicU64,
    /// Puts Zenoh refused.
    pub put_errors: AtomicU64,
}

/// A local source's sink under federation: its frames to this host's vehicles first, then a
/// copy to the outbox. Never waits.
pub struct RoomTap {
    inner: Arc<dyn PoseSink>,
    room: usize,
    tx: mpsc::Sender<OutFrame>,
    stats: Arc<MocapPublishStats>,
}

impl PoseSink for RoomTap {
    fn poses(&self, frame: &[BodyPose]) {
        self.inner.poses(frame);
        let now = Instant::now();
        let latency = frame.first().map_or(Duration::ZERO, |p| {
            now.saturating_duration_since(p.captured)
        });
        let out = OutFrame {
            room: self.room,
            received: SystemTime::now(),
            latency,
            poses: frame.to_vec(),
        };
        if self.tx.try_send(out).is_err() {
            let n = self.stats.outbox_full.fetch_add(1, Ordering::Relaxed);
            if n == 0 {
                tracing::warn!("federation: the mocap outbox is full; frames are not published");
            }
        }
    }
}

/// The sending end of a `kind = "federation"` source's inbox, as a Zenoh callback holds it.
#[derive(Debug, Clone)]
pub struct Inbox {
    tx: mpsc::Sender<Vec<u8>>,
    drops: Arc<AtomicU64>,
}

impl Inbox {
    /// One sample's payload; dropped and counted when the inbox is full. Never waits.
    pub fn offer(&self, payload: Vec<u8>) {
        if self.tx.try_send(payload).is_err() {
            self.drops.fetch_add(1, Ordering::Relaxed);
        }
    }
}

/// Both ends of the daemon's mocap federation (see the module docs). Cheap to share.
#[derive(Debug, Default)]
pub struct MocapLinks {
    /// The rooms this host publishes, in config order.
    published_rooms: Vec<String>,
    outbox_tx: Option<mpsc::Sender<OutFrame>>,
    outbox_rx: Mutex<Option<mpsc::Receiver<OutFrame>>>,
    /// `(room, inbox)` per `kind = "federation"` source.
    inboxes: Vec<(String, Inbox)>,
    /// One per published room, in the same order.
    publish_stats: Vec<Arc<MocapPublishStats>>,
}

impl std::fmt::Debug for RoomTap {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RoomTap").field("room", &self.room).finish()
    }
}

impl MocapLinks {
    /// The links `config` asks for, with no task started yet; empty without an enabled
    /// `[federation]`.
    pub fn new(config: &Config) -> MocapLinks {
        if !config.federation.enabled {
            return MocapLinks::default();
        }
        let published_rooms: Vec<String> = config
            .mocap
            .iter()
            .filter(|m| m.kind != MocapKind::Federation)
            .map(|m| m.room.clone())
            .collect();
        let (tx, rx) = mpsc::channel(OUTBOX_FRAMES);
        MocapLinks {
            publish_stats: published_rooms.iter().map(|_| Arc::default()).collect(),
            published_rooms,
            outbox_tx: Some(tx),
            outbox_rx: Mutex::new(Some(rx)),
            inboxes: Vec::new(),
        }
    }

    /// The sink for the local source of `room`: `inner` itself when nothing is published.
    pub fn tap(&self, room: &str, inner: Arc<dyn PoseSink>) -> Arc<dyn PoseSink> {
        let index = self.published_rooms.iter().position(|r| r == room);
        let stats = index.and_then(|i| self.publish_stats.get(i));
        match (index, stats, &self.outbox_tx) {
            (Some(room), Some(stats), Some(tx)) => Arc::new(RoomTap {
                inner,
                room,
                tx: tx.clone(),
                stats: Arc::clone(stats),
            }),
            _ => inner,
        }
    }

    /// Starts the inbox task of the `kind = "federation"` source of `room`, delivering to
    /// `sink`; its statistics are the source's, as a network source's are.
    pub fn spawn_inbox(
        &mut self,
        room: &str,
        stale_after: Duration,
        sink: Arc<dyn PoseSink>,
        shutdown: CancellationToken,
    ) -> Result<(tokio::task::JoinHandle<()>, watch::Receiver<MocapStats>), MocapError> {
        // The payload is in the API's world frame; the default preset takes it to NED.
        let transform = NedTransform::from_config(&FrameTransform::default())?;
        let (tx, rx) = mpsc::channel(INBOX_SAMPLES);
        let drops = Arc::new(AtomicU64::new(0));
        self.inboxes.push((
            room.to_owned(),
            Inbox {
                tx,
                drops: Arc::clone(&drops),
            },
        ));
        let (keeper, stats) = StatsKeeper::new("federation", &NetTuning::default(), stale_after);
        let task = InboxTask {
            room: room.to_owned(),
            rx,
            drops,
            sink,
            keeper,
            transform,
            order: FrameOrder::default(),
            epoch: Instant::now(),
            stale: 0,
            lost: 0,
            last_captured: None,
        };
        Ok((tokio::spawn(task.run(shutdown)), stats))
    }

    pub fn published_rooms(&self) -> &[String] {
        &self.published_rooms
    }

    pub fn inboxes(&self) -> &[(String, Inbox)] {
        &self.inboxes
    }

    /// The publisher's counters of each room of [`MocapLinks::published_rooms`], in order.
    pub fn publish_stats(&self) -> &[Arc<MocapPublishStats>] {
        &self.publish_stats
    }

    /// The publisher task's end of the outbox, once (the federation's [`start`] takes it).
    pub fn take_outbox(&self) -> Option<mpsc::Receiver<OutFrame>> {
        self.outbox_rx
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .take()
    }
}

/// A frame's bodies in the API's world frame (z up), from this host's NED poses.
pub fn encode_frame(
    room: &str,
    host: &str,
    epoch_ns: u64,
    sequence: u64,
    received: SystemTime,
    latency: Duration,
    poses: &[BodyPose],
) -> pb::MocapFrame {
    let bodies = poses
        .iter()
        .map(|p| {
            let [x, y, z, w] = p.quaternion;
            pb::MocapBody {
                name: p.body.clone(),
                pose: Some(pb::Pose {
                    position: Some(crate::server::convert::ned_to_world(p.position_ned_m)),
                    // M·R·Mᵀ with M the half turn about x: the vector part's y and z change
                    // sign (the inverse of the zup_to_ned preset).
                    orientation: Some(pb::Quaternion {
                        x: f64::from(x),
                        y: -f64::from(y),
                        z: -f64::from(z),
                        w: f64::from(w),
                    }),
                }),
            }
        })
        .collect();
    pb::MocapFrame {
        room: room.to_owned(),
        host: host.to_owned(),
        epoch_ns,
        sequence,
        received: Some(prost_types::Timestamp::from(received)),
        latency: prost_types::Duration::try_from(latency).ok(),
        bodies,
    }
}

/// Why a sample is not a frame of this room.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum FrameError {
    #[error("not a radiod.v1.MocapFrame: {0}")]
    Decode(String),
    #[error("a frame of room {found:?} under room {expected:?}'s key")]
    OtherRoom { expected: String, found: String },
    #[error("{0} bodies in one frame: at most {MAX_BODIES}")]
    TooManyBodies(usize),
    #[error("no sequence number (frames count from 1)")]
    NoSequence,
}

/// The frame in `payload`, checked to be of `room`.
pub fn decode_frame(room: &str, payload: &[u8]) -> Result<pb::MocapFrame, FrameError> {
    let f = pb::MocapFrame::decode(payload).map_err(|e| FrameError::Decode(e.to_string()))?;
    if f.room != room {
        return Err(FrameError::OtherRoom {
            expected: room.to_owned(),
            found: f.room,
        });
    }
    if f.bodies.len() > MAX_BODIES {
        return Err(FrameError::TooManyBodies(f.bodies.len()));
    }
    if f.sequence == 0 {
        return Err(FrameError::NoSequence);
    }
    Ok(f)
}

/// How long before `wall_now` the frame was captured: the publisher's receive time's age plus
/// the source's latency, each believed up to [`MAX_AGE`] (hosts' clocks differ by their NTP
/// error; a larger difference is a clock that is wrong, not a frame that old).
pub fn frame_age(f: &pb::MocapFrame, wall_now: SystemTime) -> Duration {
    let received = f
        .received
        .and_then(|t| SystemTime::try_from(t).ok())
        .and_then(|t| wall_now.duration_since(t).ok())
        .filter(|a| *a <= MAX_AGE)
        .unwrap_or(Duration::ZERO);
    let latency = f
        .latency
        .and_then(|d| Duration::try_from(d).ok())
        .filter(|a| *a <= MAX_AGE)
        .unwrap_or(Duration::ZERO);
    received + latency
}

/// A frame's bodies in NED, as a local source would hand them over: through the source's
/// transform, non-finite or zero-quaternion poses left out.
pub fn frame_poses(
    f: &pb::MocapFrame,
    transform: &NedTransform,
    captured: Instant,
    out: &mut Vec<BodyPose>,
) {
    out.clear();
    for b in &f.bodies {
        let Some(pose) = &b.pose else { continue };
        let (Some(p), Some(q)) = (&pose.position, &pose.orientation) else {
            continue;
        };
        if let Some(bp) = transform.to_ned(&b.name, [p.x, p.y, p.z], [q.x, q.y, q.z, q.w], captured)
        {
            out.push(bp);
        }
    }
}

/// A `kind = "federation"` source: its inbox, into the router.
struct InboxTask {
    room: String,
    rx: mpsc::Receiver<Vec<u8>>,
    drops: Arc<AtomicU64>,
    sink: Arc<dyn PoseSink>,
    keeper: StatsKeeper,
    transform: NedTransform,
    order: FrameOrder,
    epoch: Instant,
    stale: u64,
    lost: u64,
    last_captured: Option<Instant>,
}

impl InboxTask {
    async fn run(mut self, shutdown: CancellationToken) {
        let mut poses = Vec::new();
        let mut last_frame: Option<Instant> = None;
        loop {
            let now = Instant::now();
            let wake = self
                .keeper
                .next_publish()
                .max(now + Duration::from_millis(1));
            let wake = match last_frame {
                Some(t) if t + SILENCE > now => wake.min(t + SILENCE),
                _ => wake,
            };
            let got = tokio::select! {
                () = shutdown.cancelled() => return,
                m = self.rx.recv() => match m {
                    Some(bytes) => Some(bytes),
                    None => return,
                },
                () = tokio::time::sleep_until(wake) => None,
            };
            let now = Instant::now();
            if let Some(bytes) = got {
                if self.handle(now, &bytes, &mut poses) {
                    last_frame = Some(now);
                }
            }
            if last_frame.is_some_and(|t| now.saturating_duration_since(t) >= SILENCE) {
                last_frame = None;
                self.keeper.disconnected("no frames from the federation");
                tracing::warn!(room = %self.room, "federation: the room's mocap frames stopped");
            }
            self.keeper.federation_counts(
                self.stale,
                self.lost,
                self.drops.load(Ordering::Relaxed),
            );
            self.keeper.maybe_publish(now);
        }
    }

    /// One sample: `true` when it was a frame taken and routed.
    fn handle(&mut self, now: Instant, bytes: &[u8], poses: &mut Vec<BodyPose>) -> bool {
        let f = match decode_frame(&self.room, bytes) {
            Ok(f) => f,
            Err(e) => {
                self.keeper.decode_error(&e);
                return false;
            }
        };
        let since = now.saturating_duration_since(self.epoch);
        match self.order.handle(since, f.epoch_ns, f.sequence) {
            Order::Stale => {
                self.stale += 1;
                return false;
            }
            Order::Take { lost } => self.lost += lost,
        }
        // Never before the previous frame's: frames are taken in order, and an age that
        // is not believed (a clock off by a second) must not send a pose back in time.
        let captured = now
            .checked_sub(frame_age(&f, SystemTime::now()))
            .unwrap_or(now)
            .max(self.last_captured.unwrap_or(self.epoch));
        self.last_captured = Some(captured);
        frame_poses(&f, &self.transform, captured, poses);
        self.keeper.connected();
        self.sink.poses(poses);
        self.keeper.frame(now, poses);
        true
    }
}

#[cfg(feature = "federation")]
pub use self::zenoh_side::{start, MocapDeclarations};

#[cfg(feature = "federation")]
mod zenoh_side {
    use super::*;
    use crate::federation::{Federation, FederationError};
    use zenoh::qos::{CongestionControl, Priority};
    use zenoh::Session;

    /// What keeps the room subscriptions declared; dropped with the session.
    pub struct MocapDeclarations {
        _subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
    }

    impl std::fmt::Debug for MocapDeclarations {
        fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            f.debug_struct("MocapDeclarations")
                .field("subscribers", &self._subscribers.len())
                .finish()
        }
    }

    /// Connects `links` to the session: a publisher per room this host publishes (and the
    /// task that feeds them from the outbox), a subscriber per `kind = "federation"` source.
    pub async fn start(
        session: &Session,
        fed: &Federation,
        links: &MocapLinks,
        shutdown: &CancellationToken,
    ) -> Result<MocapDeclarations, FederationError> {
        let keys = fed.keys().clone();
        let mut subscribers = Vec::new();
        for (room, inbox) in links.inboxes() {
            let inbox = inbox.clone();
            let s = session
                .declare_subscriber(keys.mocap_frame(room))
                .callback(move |s| inbox.offer(s.payload().to_bytes().into_owned()))
                .await
                .map_err(|e| FederationError::Declare {
                    what: format!("the subscriber of room {room}'s mocap"),
                    message: e.to_string(),
                })?;
            subscribers.push(s);
        }
        let Some(mut outbox) = links.take_outbox() else {
            return Ok(MocapDeclarations {
                _subscribers: subscribers,
            });
        };
        let mut publishers = Vec::new();
        for room in links.published_rooms() {
            let p = session
                .declare_publisher(keys.mocap_frame(room))
                .priority(Priority::RealTime)
                .express(true)
                .congestion_control(CongestionControl::Drop)
                .await
                .map_err(|e| FederationError::Declare {
                    what: format!("the publisher of room {room}'s mocap"),
                    message: e.to_string(),
                })?;
            publishers.push((room.clone(), p));
        }
        let epoch_ns = SystemTime::now()
            .duration_since(SystemTime::UNIX_EPOCH)
            .map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX));
        let host = fed.host().to_owned();
        let stats = links.publish_stats().to_vec();
        let shutdown = shutdown.clone();
        tokio::spawn(async move {
            let mut sequence = vec![0u64; publishers.len()];
            loop {
                let frame = tokio::select! {
                    () = shutdown.cancelled() => break,
                    f = outbox.recv() => match f {
                        Some(f) => f,
                        None => break,
                    },
                };
                let (Some((room, publisher)), Some(seq), Some(stats)) = (
                    publishers.get(frame.room),
                    sequence.get_mut(frame.room),
                    stats.get(frame.room),
                ) else {
                    continue;
                };
                *seq += 1;
                let bytes = encode_frame(
                    room,
                    &host,
                    epoch_ns,
                    *seq,
                    frame.received,
                    frame.latency,
                    &frame.poses,
                )
                .encode_to_vec();
                // With congestion control drop, a put waits at most Zenoh's
                // `wait_before_drop` (1 ms) for a full queue; only this task waits.
                let c = match publisher.put(bytes).await {
                    Ok(()) => &stats.published,
                    Err(_) => &stats.put_errors,
                };
                c.fetch_add(1, Ordering::Relaxed);
            }
        });
        Ok(MocapDeclarations {
            _subscribers: subscribers,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ms(v: u64) -> Duration {
        Duration::from_millis(v)
    }

    #[test]
    fn frames_are_taken_in_order_and_stale_ones_are_dropped() {
        let mut o = FrameOrder::default();
        assert_eq!(o.handle(ms(0), 7, 1), Order::Take { lost: 0 });
        assert_eq!(o.handle(ms(10), 7, 2), Order::Take { lost: 0 });
        // A duplicate and an older frame.
        assert_eq!(o.handle(ms(11), 7, 2), Order::Stale);
        assert_eq!(o.handle(ms(12), 7, 1), Order::Stale);
        // Two lost on the way.
        assert_eq!(o.handle(ms(40), 7, 5), Order::Take { lost: 2 });
        // The one that came late is stale now.
        assert_eq!(o.handle(ms(41), 7, 4), Order::Stale);
        // A restarted publisher: a newer epoch, its sequence from 1.
        assert_eq!(o.handle(ms(50), 9, 1), Order::Take { lost: 0 });
        // The old epoch's frames are stale while the new one is heard...
        assert_eq!(o.handle(ms(60), 7, 6), Order::Stale);
        // ...and followed again once nothing newer has been taken for ORDER_RESET.
        let later = ms(50) + ORDER_RESET;
        assert_eq!(o.handle(later, 7, 7), Order::Take { lost: 0 });
        assert_eq!(o.handle(later + ms(10), 7, 8), Order::Take { lost: 0 });
    }

    #[test]
    fn a_shuffled_stream_yields_an_increasing_subsequence() {
        // Sequence numbers 1..=200 in a scrambled order (a fixed permutation: 37 is prime
        // to 200): whatever is taken is strictly increasing, and stale + taken = sent.
        let mut o = FrameOrder::default();
        let mut taken = Vec::new();
        let mut stale = 0;
        for i in 0..200u64 {
            let seq = (i * 37) % 200 + 1;
            match o.handle(ms(i), 1, seq) {
                Order::Take { .. } => taken.push(seq),
                Order::Stale => stale += 1,
            }
        }
        assert!(taken.windows(2).all(|w| w[0] < w[1]), "{taken:?}");
        assert_eq!(taken.len() + stale, 200);
    }

    fn pose(body: &str, p: [f32; 3], q: [f32; 4]) -> BodyPose {
        BodyPose {
            body: body.to_owned(),
            position_ned_m: p,
            quaternion: q,
            yaw_rad: 0.0,
            captured: Instant::now(),
        }
    }

    #[test]
    fn a_frame_round_trips_through_the_world_frame() {
        let s = std::f32::consts::FRAC_1_SQRT_2;
        // NED: 1 m forward, 2 m right, 0.5 m up; yawed 90° (about NED z, down).
        let sent = vec![pose("cf1", [1.0, 2.0, -0.5], [0.0, 0.0, s, s])];
        let t = SystemTime::UNIX_EPOCH + Duration::from_secs(1_000_000);
        let f = encode_frame("north", "a", 5, 3, t, ms(4), &sent);
        let world = f.bodies[0]
            .pose
            .as_ref()
            .unwrap()
            .position
            .as_ref()
            .unwrap();
        assert_eq!((world.x, world.y, world.z), (1.0, -2.0, 0.5));
        let bytes = f.encode_to_vec();
        let back = decode_frame("north", &bytes).unwrap();
        assert_eq!(back, f);
        let transform = NedTransform::from_config(&FrameTransform::default()).unwrap();
        let mut out = Vec::new();
        frame_poses(&back, &transform, Instant::now(), &mut out);
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].body, "cf1");
        for (a, b) in out[0].position_ned_m.iter().zip(sent[0].position_ned_m) {
            assert!((a - b).abs() < 1e-6, "{out:?}");
        }
        for (a, b) in out[0].quaternion.iter().zip(sent[0].quaternion) {
            assert!((a - b).abs() < 1e-6, "{out:?}");
        }
        assert!((out[0].yaw_rad - std::f32::consts::FRAC_PI_2).abs() < 1e-5);
        // The age: 2 ms since the publisher received it, plus the source's 4 ms.
        assert_eq!(frame_age(&back, t + ms(2)), ms(6));
        // A clock a minute off is not believed; the source's latency still is.
        assert_eq!(frame_age(&back, t + Duration::from_secs(60)), ms(4));
    }

    #[test]
    fn foreign_or_broken_payloads_are_typed_errors() {
        assert!(matches!(
            decode_frame("north", b"\xff\xff\xff"),
            Err(FrameError::Decode(_))
        ));
        let t = SystemTime::UNIX_EPOCH;
        let f = encode_frame("south", "a", 1, 1, t, ms(0), &[]).encode_to_vec();
        assert!(matches!(
            decode_frame("north", &f),
            Err(FrameError::OtherRoom { .. })
        ));
        let f = encode_frame("north", "a", 1, 0, t, ms(0), &[]).encode_to_vec();
        assert_eq!(decode_frame("north", &f), Err(FrameError::NoSequence));
        let many: Vec<BodyPose> = (0..=MAX_BODIES)
            .map(|i| pose(&format!("b{i}"), [0.0; 3], [0.0, 0.0, 0.0, 1.0]))
            .collect();
        let f = encode_frame("north", "a", 1, 1, t, ms(0), &many).encode_to_vec();
        assert_eq!(
            decode_frame("north", &f),
            Err(FrameError::TooManyBodies(MAX_BODIES + 1))
        );
        // A body without a pose, or with a zero quaternion, is left out, not a panic.
        let mut f = encode_frame(
            "north",
            "a",
            1,
            1,
            t,
            ms(0),
            &[pose("z", [0.0; 3], [0.0; 4])],
        );
        f.bodies.push(pb::MocapBody {
            name: "none".into(),
            pose: None,
        });
        let transform = NedTransform::from_config(&FrameTransform::default()).unwrap();
        let mut out = Vec::new();
        frame_poses(&f, &transform, Instant::now(), &mut out);
        assert!(out.is_empty(), "{out:?}");
    }
}
