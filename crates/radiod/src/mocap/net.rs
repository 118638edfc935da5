//! What the NatNet and VRPN tasks share: their start ([`spawn_source`] and the task's
//! [`Base`]), parsing `host[:port]`, the config's frame transform as the `mocap` crate's
//! [`mapping::FrameTransform`], the reconnect loop with its backoff ([`reconnect`]), and the
//! statistics keeper behind each source's [`watch`].

use std::collections::BTreeMap;
use std::future::Future;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use mocap::mapping::{self, MappingError, Pose, RateMonitor};
use tokio::sync::watch;
use tokio::time::Instant;
use tokio_util::sync::CancellationToken;

use super::{BodyPose, MocapError, MocapSource, MocapStats, PoseSink};
use crate::config;

/// Bodies given per-body statistics; beyond this their poses are still delivered but only
/// counted in [`MocapStats::untracked_poses`] (a server announcing thousands of bodies must
/// not grow the stats without bound).
pub const MAX_TRACKED_BODIES: usize = 256;
/// Window of the per-body rate.
const RATE_WINDOW: Duration = Duration::from_secs(1);
/// Samples a rate monitor keeps: rates up to 1 kHz are measured exactly.
const RATE_SAMPLES: usize = 1000;
/// Decode errors logged one by one; after these, every [`LOG_EVERY`]th.
const LOG_FIRST: u64 = 10;
const LOG_EVERY: u64 = 1000;

/// Timing of a network source. [`Default`] suits a lab; tests shorten it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct NetTuning {
    /// First wait before reconnecting; doubles per failed attempt up to `backoff_max`.
    pub backoff_min: Duration,
    pub backoff_max: Duration,
    /// A session that received nothing for this long is over (server gone or restarted).
    pub silence_timeout: Duration,
    /// How long a connection attempt (TCP connect, NatNet SERVERINFO) may take.
    pub connect_timeout: Duration,
    /// Statistics are published at most this often (and on every connect, disconnect and
    /// error).
    pub stats_interval: Duration,
}

impl Default for NetTuning {
    fn default() -> Self {
        Self {
            backoff_min: Duration::from_millis(200),
            backoff_max: Duration::from_secs(5),
            silence_timeout: Duration::from_secs(3),
            connect_timeout: Duration::from_secs(3),
            stats_interval: Duration::from_millis(100),
        }
    }
}

/// Bounded exponential backoff.
#[derive(Debug, Clone)]
pub(crate) struct Backoff {
    min: Duration,
    max: Duration,
    next: Duration,
}

impl Backoff {
    pub(crate) fn new(t: &NetTuning) -> Self {
        let min = t.backoff_min.max(Duration::from_millis(1));
        Self {
            min,
            max: t.backoff_max.max(min),
            next: min,
        }
    }

    /// The wait before the next attempt; the one after is twice as long, up to the maximum.
    pub(crate) fn next_wait(&mut self) -> Duration {
        let w = self.next;
        self.next = (self.next * 2).min(self.max);
        w
    }

    /// A session worked: start again from the minimum.
    pub(crate) fn reset(&mut self) {
        self.next = self.min;
    }
}

/// What every network source's task holds beside its protocol's own settings.
pub(crate) struct Base {
    pub(crate) host: String,
    pub(crate) port: u16,
    pub(crate) transform: NedTransform,
    pub(crate) tuning: NetTuning,
    pub(crate) sink: Arc<dyn PoseSink>,
    pub(crate) keeper: StatsKeeper,
}

/// Which network source: its config kind, the port an address without one means, and the
/// name its statistics and logs carry.
pub(crate) struct Protocol {
    pub(crate) kind: config::MocapKind,
    pub(crate) default_port: u16,
    pub(crate) name: &'static str,
}

/// Starts a network source: checks `config` for a source of `protocol`'s kind (the kind, an
/// address, the frame transform, a running tokio runtime), sets up its statistics, and runs
/// the task `task` builds from the [`Base`] under [`reconnect`] until `shutdown`.
pub(crate) fn spawn_source<T: Source + Send + 'static>(
    config: &config::MocapConfig,
    protocol: &Protocol,
    tuning: NetTuning,
    sink: Arc<dyn PoseSink>,
    shutdown: CancellationToken,
    task: impl FnOnce(Base) -> T,
) -> Result<MocapSource, MocapError> {
    if config.kind != protocol.kind {
        return Err(MocapError::WrongKind {
            expected: protocol.kind,
            found: config.kind,
        });
    }
    let address = config
        .address
        .as_deref()
        .ok_or(MocapError::MissingAddress { kind: config.kind })?;
    let (host, port) = split_host_port(address, protocol.default_port)?;
    let transform = NedTransform::from_config(&config.frame)?;
    let runtime = tokio::runtime::Handle::try_current().map_err(|_| MocapError::NoRuntime)?;
    let stale = Duration::from_millis(u64::from(config.stale_after_ms));
    let (keeper, stats) = StatsKeeper::new(protocol.name, &tuning, stale);
    let task = task(Base {
        host,
        port,
        transform,
        tuning,
        sink,
        keeper,
    });
    Ok(MocapSource {
        task: runtime.spawn(reconnect(task, shutdown)),
        stats,
    })
}

/// How one connection session of a source ended.
#[derive(Debug)]
pub(crate) enum Ended {
    Shutdown,
    /// The server went away or broke the protocol: reconnect after the backoff.
    Lost(&'static str),
    /// A socket error: counted, then reconnect after the backoff.
    Io(std::io::Error),
}

/// A network source as [`reconnect`] runs it: one connection session at a time.
pub(crate) trait Source {
    fn base(&mut self) -> &mut Base;
    /// Connects and delivers poses until the session ends; sets `delivered` once a pose has
    /// reached the sink (a session that delivered restarts the backoff from its minimum).
    fn session(
        &mut self,
        shutdown: &CancellationToken,
        delivered: &mut bool,
    ) -> impl Future<Output = Ended> + Send;
}

/// Runs `source`'s sessions until `shutdown`: each end is counted in the statistics, then the
/// task waits out the bounded exponential [`Backoff`] and connects again.
pub(crate) async fn reconnect(mut source: impl Source, shutdown: CancellationToken) {
    let mut backoff = Backoff::new(&source.base().tuning);
    loop {
        let mut delivered = false;
        let why = match source.session(&shutdown, &mut delivered).await {
            Ended::Shutdown => return,
            Ended::Lost(why) => why.to_owned(),
            Ended::Io(e) => {
                source.base().keeper.io_error(&e);
                e.to_string()
            }
        };
        source.base().keeper.disconnected(&why);
        if delivered {
            backoff.reset();
        }
        tokio::select! {
            () = shutdown.cancelled() => return,
            () = tokio::time::sleep(backoff.next_wait()) => {}
        }
    }
}

/// `host`, `host:port`, `[v6]:port`; `tcp://` is accepted in front (VRPN's own spelling).
pub(crate) fn split_host_port(
    address: &str,
    default_port: u16,
) -> Result<(String, u16), MocapError> {
    let bad = || MocapError::BadAddress {
        address: address.to_owned(),
    };
    let a = address.trim();
    let a = a.strip_prefix("tcp://").unwrap_or(a);
    if a.is_empty() {
        return Err(bad());
    }
    if let Ok(sa) = a.parse::<SocketAddr>() {
        return Ok((sa.ip().to_string(), sa.port()));
    }
    if a.parse::<std::net::IpAddr>().is_ok() {
        return Ok((a.to_owned(), default_port));
    }
    match a.rsplit_once(':') {
        Some((host, port)) => {
            let port = port.parse::<u16>().map_err(|_| bad())?;
            if host.is_empty() || host.contains(':') {
                return Err(bad());
            }
            Ok((host.to_owned(), port))
        }
        None => Ok((a.to_owned(), default_port)),
    }
}

/// Resolves `host:port`, preferring IPv4 (NatNet servers are IPv4).
pub(crate) async fn resolve(host: &str, port: u16) -> std::io::Result<SocketAddr> {
    let addrs: Vec<SocketAddr> = tokio::net::lookup_host((host, port)).await?.collect();
    addrs
        .iter()
        .find(|a| a.is_ipv4())
        .or(addrs.first())
        .copied()
        .ok_or_else(|| std::io::Error::new(std::io::ErrorKind::NotFound, "no address"))
}

/// The config's frame transform, as the mapping module applies it: `p_ned = M·p + t`,
/// `R_ned = M·R·Mᵀ` (world and body axes re-expressed alike, so a z-up body frame x forward,
/// y left becomes NED's x forward, y right).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NedTransform(mapping::FrameTransform);

impl NedTransform {
    /// Accepts signed axis permutations (every preset). A general rotation is refused with
    /// [`MocapError::Frame`]: `M·R·Mᵀ` would also turn the body axes by the room's rotation.
    pub fn from_config(frame: &config::FrameTransform) -> Result<Self, MocapError> {
        let e = frame.explicit();
        let row = |i: usize| -> [f64; 3] {
            let r = e.matrix.get(i);
            [0, 1, 2].map(|j| r.and_then(|r| r.get(j)).copied().unwrap_or(f64::NAN))
        };
        let off = [0, 1, 2].map(|j| e.offset_m.get(j).copied().unwrap_or(f64::NAN));
        mapping::FrameTransform::new([row(0), row(1), row(2)], off)
            .map(Self)
            .map_err(|err: MappingError| MocapError::Frame(err.to_string()))
    }

    /// A source pose (`[x, y, z, w]` quaternion) in NED, with its yaw; `None` for a pose
    /// that is not finite, has a zero quaternion, or does not fit f32.
    pub fn to_ned(
        &self,
        body: &str,
        pos: [f64; 3],
        quat: [f64; 4],
        captured: Instant,
    ) -> Option<BodyPose> {
        let pose = Pose::new(pos, quat).ok()?;
        let ned = self.0.apply(pose);
        let p = ned.pos.map(|v| v as f32);
        let q = ned.quat.map(|v| v as f32);
        let yaw = ned.yaw() as f32;
        if !(p.iter().chain(q.iter()).all(|v| v.is_finite()) && yaw.is_finite()) {
            return None;
        }
        Some(BodyPose {
            body: body.to_owned(),
            position_ned_m: p,
            quaternion: q,
            yaw_rad: yaw,
            captured,
        })
    }
}

/// Owns a source's [`MocapStats`], the per-body rate monitors and the `watch` sender.
#[derive(Debug)]
pub(crate) struct StatsKeeper {
    stats: MocapStats,
    monitors: BTreeMap<String, RateMonitor>,
    tx: watch::Sender<MocapStats>,
    epoch: Instant,
    /// Our own frame counter for the rate monitors: server frame numbers restart with the
    /// server, which the monitors would take for stale frames.
    seq: i64,
    last_publish: Option<Instant>,
    interval: Duration,
    stale_after: Duration,
    source: &'static str,
}

impl StatsKeeper {
    pub(crate) fn new(
        source: &'static str,
        tuning: &NetTuning,
        stale_after: Duration,
    ) -> (Self, watch::Receiver<MocapStats>) {
        let (tx, rx) = watch::channel(MocapStats::default());
        (
            Self {
                stats: MocapStats::default(),
                monitors: BTreeMap::new(),
                tx,
                epoch: Instant::now(),
                seq: 0,
                last_publish: None,
                interval: tuning.stats_interval,
                stale_after,
                source,
            },
            rx,
        )
    }

    fn since_epoch(&self, now: Instant) -> Duration {
        now.saturating_duration_since(self.epoch)
    }

    /// A frame was handed to the sink at `now`.
    pub(crate) fn frame(&mut self, now: Instant, poses: &[BodyPose]) {
        self.seq += 1;
        self.stats.frames += 1;
        self.stats.poses += poses.len() as u64;
        let t = self.since_epoch(now);
        for p in poses {
            if !self.monitors.contains_key(&p.body) {
                if self.monitors.len() >= MAX_TRACKED_BODIES {
                    self.stats.untracked_poses += 1;
                    continue;
                }
                self.monitors
                    .insert(p.body.clone(), RateMonitor::new(RATE_WINDOW, RATE_SAMPLES));
            }
            if let Some(m) = self.monitors.get_mut(&p.body) {
                m.handle_frame(t, self.seq, true);
            }
            self.stats.bodies.entry(p.body.clone()).or_default().poses += 1;
        }
        self.maybe_publish(now);
    }

    pub(crate) fn connected(&mut self) {
        if !self.stats.connected {
            self.stats.connected = true;
            self.stats.connects += 1;
            tracing::info!(source = self.source, "mocap server connected");
            self.publish(Instant::now());
        }
    }

    pub(crate) fn disconnected(&mut self, why: &str) {
        if self.stats.connected {
            self.stats.connected = false;
            self.stats.disconnects += 1;
            tracing::warn!(source = self.source, why, "mocap server lost");
        }
        self.stats.last_error = Some(why.to_owned());
        self.publish(Instant::now());
    }

    /// A datagram or message that did not decode.
    pub(crate) fn decode_error(&mut self, e: &dyn std::fmt::Display) {
        self.stats.decode_errors += 1;
        let n = self.stats.decode_errors;
        if n <= LOG_FIRST || n.is_multiple_of(LOG_EVERY) {
            tracing::warn!(source = self.source, count = n, error = %e, "mocap decode error");
        }
        self.stats.last_error = Some(e.to_string());
        self.publish(Instant::now());
    }

    pub(crate) fn io_error(&mut self, e: &dyn std::fmt::Display) {
        self.stats.io_errors += 1;
        tracing::warn!(source = self.source, error = %e, "mocap IO error");
        self.stats.last_error = Some(e.to_string());
        self.publish(Instant::now());
    }

    /// A federation source's own counters (`federation::mocap`), published with the rest.
    pub(crate) fn federation_counts(&mut self, stale: u64, lost: u64, queue_drops: u64) {
        self.stats.stale_frames = stale;
        self.stats.lost_frames = lost;
        self.stats.queue_drops = queue_drops;
    }

    /// When the next periodic publication is due.
    pub(crate) fn next_publish(&self) -> Instant {
        self.last_publish
            .map_or_else(Instant::now, |t| t + self.interval)
    }

    pub(crate) fn maybe_publish(&mut self, now: Instant) {
        if self.last_publish.is_none_or(|t| now >= t + self.interval) {
            self.publish(now);
        }
    }

    pub(crate) fn publish(&mut self, now: Instant) {
        let t = self.since_epoch(now);
        for (name, m) in &mut self.monitors {
            if let Some(b) = self.stats.bodies.get_mut(name) {
                b.rate_hz = m.rate_hz(t);
                b.last_age = m.age(t);
                b.stale = b.last_age.is_some_and(|a| a > self.stale_after);
            }
        }
        self.last_publish = Some(now);
        // No receivers left is fine: the source keeps feeding its sink.
        self.tx.send_replace(self.stats.clone());
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{FramePreset, FrameTransform};

    #[test]
    fn addresses() {
        assert_eq!(
            split_host_port("192.168.1.10", 1510).unwrap(),
            ("192.168.1.10".into(), 1510)
        );
        assert_eq!(
            split_host_port("mocap.lab:3883", 1).unwrap(),
            ("mocap.lab".into(), 3883)
        );
        assert_eq!(
            split_host_port("tcp://127.0.0.1:4000", 1).unwrap(),
            ("127.0.0.1".into(), 4000)
        );
        assert_eq!(split_host_port("::1", 7).unwrap(), ("::1".into(), 7));
        assert_eq!(split_host_port("[::1]:9", 7).unwrap(), ("::1".into(), 9));
        for bad in ["", "host:", "host:99999", ":5", "tcp://"] {
            assert!(split_host_port(bad, 1).is_err(), "{bad}");
        }
    }

    #[test]
    fn backoff_doubles_to_the_cap_and_resets() {
        let t = NetTuning {
            backoff_min: Duration::from_millis(100),
            backoff_max: Duration::from_millis(350),
            ..NetTuning::default()
        };
        let mut b = Backoff::new(&t);
        let w: Vec<u64> = (0..4).map(|_| b.next_wait().as_millis() as u64).collect();
        assert_eq!(w, [100, 200, 350, 350]);
        b.reset();
        assert_eq!(b.next_wait(), Duration::from_millis(100));
    }

    #[test]
    fn zup_preset_to_ned_with_yaw() {
        let t = NedTransform::from_config(&FrameTransform::Preset(FramePreset::ZupToNed)).unwrap();
        let h = std::f64::consts::FRAC_1_SQRT_2;
        // Yawed +90° about z up is facing left (west): −90° in NED.
        let p = t
            .to_ned("cf2", [-0.5, 0.25, 1.5], [0.0, 0.0, h, h], Instant::now())
            .unwrap();
        assert_eq!(p.position_ned_m, [-0.5, -0.25, -1.5]);
        assert!((p.yaw_rad + std::f32::consts::FRAC_PI_2).abs() < 1e-6);
        assert!(t
            .to_ned(
                "x",
                [f64::NAN, 0.0, 0.0],
                [0.0, 0.0, 0.0, 1.0],
                Instant::now()
            )
            .is_none());
        assert!(t.to_ned("x", [0.0; 3], [0.0; 4], Instant::now()).is_none());
        // The thesis preset is a proper rotation and a signed permutation: accepted.
        assert!(NedTransform::from_config(&FrameTransform::Preset(FramePreset::Thesis)).is_ok());
    }

    #[test]
    fn general_rotations_are_refused() {
        let c = std::f64::consts::FRAC_1_SQRT_2;
        let f = FrameTransform::Explicit(config::ExplicitTransform {
            matrix: vec![vec![c, -c, 0.0], vec![c, c, 0.0], vec![0.0, 0.0, 1.0]],
            offset_m: vec![0.0; 3],
        });
        assert!(matches!(
            NedTransform::from_config(&f),
            Err(MocapError::Frame(_))
        ));
    }
}
