//! The sans-IO scheduler core for one radio.
//!
//! [`Core`] owns every per-Crazyflie slot, queue, Safelink state machine and request tracker,
//! and decides what goes on the air next. It never touches a radio, a clock or a channel:
//! [`Core::poll_action`] returns the next [`Action`] for `now`, the caller performs it and reports
//! with [`Core::handle_result`]; what came down (downlink packets, finished requests, link
//! events) is collected with [`Core::poll_event`]. Time is a `Duration` since an epoch of the
//! caller's choosing. One action is outstanding at a time (the radio is half-duplex).
//!
//! # Priority order (checked every action)
//! 1. **Emergency stops**: the broadcast and unicast steps of every pending stop, repeated
//!    [`CoreConfig::estop_repeats`] times. Nothing else goes out while a step is left. The only
//!    thing that can precede an estop unicast to a CF is the Safelink resend of that CF's
//!    previous, un-acked packet (a single exchange the link requires); the broadcast copy goes
//!    out before it.
//! 2. **Broadcast positions**: packed-position packets for channel groups (see below).
//! 3. **Unicast positions**, earliest arrival first.
//! 4. **Setpoints** (fresh ones, at most one per [`CfConfig::setpoint_min_interval`] per CF, and
//!    keepalives of the latest one) and **emergency-stop watchdog keepalives**, earliest due
//!    first.
//! 5. **Traffic and polls**: send-only packets (computation), requests and null polls, in that
//!    order, round robin over the CFs that have any (one exchange per CF per round: deficit
//!    round robin with a quantum of one exchange, since an exchange costs the same whatever
//!    its size). Within a round, CFs with send-only traffic go before CFs with only requests,
//!    and those before CFs with only a poll due. Within a CF's turn: a send-only packet, else
//!    a request whose port is free, else a poll; but after [`CoreConfig::burst`] send-only
//!    packets in a row a waiting request goes next, so a saturated computation stream delays
//!    a CF's requests by a bounded number of exchanges instead of starving them. A turn may
//!    run [`CoreConfig::burst`] exchanges back to back while the CF has traffic (the dongle is
//!    on its address already, so they cost no settings transfer).
//!
//! Classes 3–5 pick, among the candidates that are due, one on the channel and rate the dongle
//! is already on (within [`CoreConfig::affinity_slack`] for 3–4; within the round for 5), which
//! groups CFs by channel and saves settings control transfers, without letting anyone wait more
//! than one slack or one round for it.
//!
//! # Address changes
//! Outside inline mode every settings change is a USB control transfer (about 1 ms on a PA),
//! and a position broadcast costs two of them each way (address and ack), so the dongle is on
//! the broadcast address once per mocap frame and must change address after it anyway. While
//! positions are being broadcast, class-5 work for a CF other than the one the dongle is
//! addressed to for its class-5 turn therefore waits for the next broadcast (the round robin
//! picks the next CF then, at no extra cost) instead of paying an address change now; the CF
//! the dongle is on keeps its turn past the burst in the meantime, or the core idles. A CF
//! whose last exchange is older than [`CoreConfig::defer_switch_max`] is not deferred, nor one
//! whose request's reply may be queued on board behind other packets (see "Requests": each
//! deferral of the polls that drain that queue makes the reply later, and after a restarted
//! link the whole startup waits on it; chaos seed 625), and nothing in classes 1–4 is. A class 3–4 exchange keeps the turn of its own CF and
//! ends anyone else's: a CF the dongle reached for a position or setpoint holds no turn, and
//! nothing waits for it (a neighbour's fresh setpoint after every broadcast, as in a landing,
//! would otherwise take each "next broadcast" the deferred CF waits for). On a PA with a 4-CF
//! ring at 100 Hz this is what makes the computation fit: one CF per 10 ms window, 8
//! exchanges, no address change (`docs/BENCHMARKS.md`).
//!
//! A CF whose exchanges keep failing is backed off (exponentially, capped), so a dead vehicle
//! cannot take the air from the others; its link is declared lost by Safelink's own rules and
//! reconnected after [`CoreConfig::reconnect_after`].
//!
//! # The dongle gone
//! [`Core::radio_lost`] (the task calls it when the dongle is unplugged or fails persistently)
//! loses every link at once: pending requests fail with [`RequestError::LinkLost`], setpoints,
//! positions and send-only packets are dropped, and until [`Core::radio_back`] the core asks
//! for no action, keeps no setpoint or position, fails new requests at once and reports every
//! link as `Lost` (the radio-wide [`RadioSchedStats::unplugged`] says why). Emergency stops
//! are kept and go out first once the dongle is back. `radio_back` starts every link afresh
//! (a new Safelink handshake: the dongle's and each Crazyflie's sequence bits start over), so
//! nothing queued before the loss reaches a vehicle after it.
//!
//! # Positions
//! A CF's [`PositionFormat`] decides the bytes. Packed formats (`StockPacked`: 4 per packet;
//! `StockPosePacked`: 2; `ThesisPacked`: 3, port 12 ch 2 with yaw) are broadcast when the radio can broadcast and at least two CFs share
//! channel, rate and format (and their address low bytes, which key the items, are distinct);
//! otherwise (also for every CF whose low byte another CF in the group shares: it would take
//! that CF's item as its own) the CF gets unicast (ext position / ext pose / thesis port 12). A group is sent
//! when every member that has a position has a fresh one, or [`CoreConfig::coalesce_window`]
//! after the oldest fresh one arrived. Packets of equal length (≥ 17 bytes) go in pairs, one
//! USB transfer per two packets; items are spread evenly over ⌈n/k⌉ packets so that pairs are
//! possible. Only fresh positions are sent: a CF's estimator never fuses one measurement twice.
//!
//! # Computation packing
//! A send-only packet that carries packed computation states (port 11 channel 3 towards the
//! vehicle: one or two agents' states in a 16-bit encoding, `docs/protocol.md`) is merged, when
//! it is its turn, with the first later one in the same CF's queue that has the same encoding,
//! room for its states and no source in common: one exchange then delivers both neighbours'
//! states on a ring, instead of one each. The partner leaves the queue (the order of the other
//! packets is kept). Counted in [`super::stats::CfStats::send_only_merged`]. Every other
//! send-only packet goes as it came.
//!
//! A packed packet at the head of the queue that no queued packet can join (a *lone* state:
//! its partner, the other neighbour's state, has not come yet) waits for one, for at most
//! [`CoreConfig::pack_hold`] (5 ms by default, half a 100 Hz period) from the first decision
//! that saw it. Meanwhile the CF gets no null poll (the held packet's own exchange polls, at
//! most the hold away, which is shorter than the busy and idle poll caps), but an exchange that
//! happens anyway takes it along (a poll while a reply is awaited). When the partner comes both go in one exchange; when the hold runs out the
//! state goes alone (`send_only_lone`, `send_only_hold_expired`), so a silent neighbour delays
//! the other's states by the hold and never starves them. Only in inline mode: on a PA a CF is
//! served in turns a few 10 ms windows apart (module docs, "Address changes"), so a held state
//! waits for a later turn, not for a partner a few ms away; holding there was measured worse
//! (6 CFs on a ring: 184.6 states/s per CF on the mean, from 192.8), and a PA keeps sending a
//! lone state at once. Nothing else waits: positions,
//! setpoints, keepalives and emergency stops are classes 1–4 and never look at the queue, and
//! requests go ahead of a held packet. Why: on a 2.0 with 12 CFs on a ring each CF's two
//! neighbour states arrive up to a few ms apart; sent at once, the first went alone and the
//! air ran out for the others (0.19 lone exchanges per CF per 10 ms, the least CF at 194
//! states/s); held, nearly every exchange carries both (`docs/BENCHMARKS.md`).
//!
//! # Polling (adaptive)
//! Every unicast exchange is a poll (the ack carries downlink). A CF's poll interval halves when
//! an ack carries data and grows by a quarter when it comes back empty, between
//! [`PollConfig::min_interval`] and a cap: [`PollConfig::awaiting_reply_interval`] while a request
//! waits for its reply, [`PollConfig::busy_interval`] while the CF has log or computation
//! traffic (configured, or seen in the last second), [`PollConfig::idle_interval`] otherwise
//! (the floor rate: 10 Hz by default). Polls are class 5, so round robin keeps a chatty CF from
//! starving the others.
//!
//! Outside inline mode a CF's turn also goes on with a poll right after an ack that carried a
//! downlink packet (up to [`CoreConfig::burst`] exchanges, and until an ack comes back
//! empty): the dongle is on that CF's address, so each packet still queued on board costs one
//! exchange now and an address change as well later. On a PA with 32 CFs streaming 10 Hz log
//! this is what makes the log fit: one packet per visit costs 1.7 ms and only 3 visits fit
//! between two position broadcasts (9.6 Hz per CF); draining takes about 1.8 packets per visit,
//! and the queues regulate it (a CF visited later has more queued). In inline mode an address
//! change is free and turns stay as they were.
//!
//! # Broadcast groups
//! Which CFs share a broadcast group depends only on their configs and on
//! [`CoreConfig::broadcast`], so the groups (and each CF's membership) are rebuilt when a CF is
//! added or removed and when broadcasting is turned off, not per decision: a decision walks the
//! CFs once (O(CFs), plus the planning of a frame's broadcasts).
//!
//! # Requests
//! A request's reply timeout ([`RequestOptions::timeout`]) runs from the ack of its uplink. A
//! reply leaves the Crazyflie behind whatever its TX queue already holds, one packet per ack:
//! after a lost link that is a hundred or more stale log and computation packets (the vehicle
//! kept producing them), more than one timeout's worth of exchanges, and a resend only puts
//! another reply at the end of that queue (chaos seeds 221, 625: a restart's protocol-version
//! query sent four times and failed while the queue drained). So until an ack comes back
//! without a downlink packet (the queue was empty then: the reply is behind nothing), each
//! downlink packet that is not its reply makes a request's timeout count from it, but never
//! past the time its own attempt and its retries left would have taken; a wait that lasted `k`
//! timeouts has used `k` attempts. No request waits longer in all than its retries allow;
//! steady traffic (an empty ack now and then) leaves timeouts and retries as they were.
//!
//! # Invariants
//! - Latest wins for positions and setpoints: a slot holds one value; a stale value is never
//!   sent after a fresh one (older mocap times are refused, a slot is consumed when sent, and a
//!   Safelink resend repeats the in-flight bytes before anything newer goes).
//! - Every queue is bounded and says where it is built what happens when full.
//! - At most one request in flight per (CF, port). A lost ack makes Safelink resend the same
//!   bytes; that is not a request retry. Only a reply timeout is.
//! - Ack payloads are untrusted: decoded with `crtp::Message::decode`, errors counted, never a
//!   panic.

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::sync::Arc;
use std::time::Duration;

use arrayvec::ArrayVec;
use crtp::localization::{Localization, PackedPose, PackedPosition};
use crtp::message::Service;
use crtp::safelink::{Ack, Frame, LinkConfig, LinkEvent, LinkState, Safelink, Timestamp};
use crtp::supervisor::Supervisor;
use crtp::thesis::{
    pack_states, Computation, LocState, StateEncoding, ThesisCommander, MAX_PACKED_STATES,
};
use crtp::uri::{Address, DataRate, RadioChannel};
use crtp::{Channel, Direction, Message, Port, MAX_PACKET};

pub use super::id::CfId;
use super::stats::{CfStats, RadioSchedStats, SchedulerStats};
use crate::radio::{AckReply, BroadcastTarget, RadioError, Target};

/// Core events kept for the caller to drain. The task drains after every action, so this only
/// fills if the caller forgets; when full the oldest event is dropped and counted.
const EVENT_CAPACITY: usize = 1024;
/// Estop steps pending at once. A stop for all CFs at most (2 packets × CFs + 2 × groups) ×
/// repeats; beyond this the newest steps are not added (an earlier stop already covers them).
const ESTOP_STEP_CAPACITY: usize = 4096;
/// Shortest packed broadcast packet the dongle can pair (two halves of 17–32 bytes).
const MIN_PAIR_LEN: usize = 17;
/// How long downlink log or computation traffic keeps a CF "busy" for polling.
const BUSY_HOLD: Duration = Duration::from_secs(1);
/// Longest `Idle` the core asks for, so housekeeping runs at least this often.
const MAX_IDLE: Duration = Duration::from_secs(1);
/// Positions count as "being broadcast" (another broadcast is expected soon, see
/// [`CoreConfig::defer_switch_max`]) for this long after the last position broadcast: two
/// periods of 100 Hz mocap.
const BROADCAST_EXPECTED_FOR: Duration = Duration::from_millis(20);

/// The default [`CoreConfig::pack_hold`].
pub const PACK_HOLD: Duration = Duration::from_millis(5);

/// Identifies one request across [`Core::request`] and [`Event::RequestDone`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct RequestId(pub u64);

/// A position in the firmware's frame (the caller converts), metres and radians, with the mocap
/// time it was measured at (same epoch as the scheduler's `now`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Position {
    pub x: f32,
    pub y: f32,
    pub z: f32,
    pub yaw: f32,
    pub t_mocap: Duration,
}

/// How a CF wants its positions. Adding a packed format means a new [`PackedFormat`] variant.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Default)]
pub enum PositionFormat {
    /// Localization ch 2, 4 positions per packet (broadcast), ch 0 ext position for unicast.
    #[default]
    StockPacked,
    /// Localization type 9, 2 poses per packet (broadcast), type 8 ext pose for unicast.
    StockPosePacked,
    /// Thesis port 12 ch 0, always unicast.
    ThesisUnicast,
    /// Thesis port 12 ch 2, 3 positions with yaw per packet (broadcast), port 12 ch 0 for
    /// unicast (docs/protocol.md).
    ThesisPacked,
}

impl PositionFormat {
    pub fn packed(self) -> Option<PackedFormat> {
        match self {
            PositionFormat::StockPacked => Some(PackedFormat::ExtPosition),
            PositionFormat::StockPosePacked => Some(PackedFormat::ExtPose),
            PositionFormat::ThesisUnicast => None,
            PositionFormat::ThesisPacked => Some(PackedFormat::ThesisPosition),
        }
    }
}

/// A broadcastable packed format: items keyed by address low byte.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum PackedFormat {
    ExtPosition,
    ExtPose,
    /// Port 12 ch 2: `{id, x, y, z, yaw}` items of 9 bytes.
    ThesisPosition,
}

impl PackedFormat {
    pub fn per_packet(self) -> usize {
        match self {
            PackedFormat::ExtPosition => crtp::localization::MAX_PACKED_POSITIONS,
            PackedFormat::ExtPose => crtp::localization::MAX_PACKED_POSES,
            PackedFormat::ThesisPosition => crtp::thesis::MAX_PACKED_POSITIONS,
        }
    }

    /// Bytes on the air for `n` items (header included).
    pub fn packet_len(self, n: usize) -> usize {
        match self {
            PackedFormat::ExtPosition => 1 + 7 * n,
            PackedFormat::ExtPose => 2 + 11 * n,
            PackedFormat::ThesisPosition => 1 + 9 * n,
        }
    }

    /// Encode the items that can be encoded; the ids of those that cannot are returned too.
    fn encode(self, items: &[(u8, Position)]) -> (Option<Frame>, usize) {
        let mut bad = 0;
        let msg = match self {
            PackedFormat::ExtPosition => {
                let positions = items
                    .iter()
                    .filter_map(|(id, p)| {
                        let r = PackedPosition::from_m(*id, [p.x, p.y, p.z]).ok();
                        bad += usize::from(r.is_none());
                        r
                    })
                    .take(crtp::localization::MAX_PACKED_POSITIONS)
                    .collect::<ArrayVec<_, 4>>();
                if positions.is_empty() {
                    return (None, bad);
                }
                Localization::ExtPositionPacked { positions }
            }
            PackedFormat::ExtPose => {
                let poses = items
                    .iter()
                    .filter_map(|(id, p)| {
                        let r = PackedPose::from_m(*id, [p.x, p.y, p.z], yaw_quat(p.yaw)).ok();
                        bad += usize::from(r.is_none());
                        r
                    })
                    .take(crtp::localization::MAX_PACKED_POSES)
                    .collect::<ArrayVec<_, 2>>();
                if poses.is_empty() {
                    return (None, bad);
                }
                Localization::ExtPosePacked { poses }
            }
            PackedFormat::ThesisPosition => {
                let items = items
                    .iter()
                    .filter_map(|(id, p)| {
                        let r =
                            crtp::thesis::PackedPosition::from_si(*id, [p.x, p.y, p.z], p.yaw).ok();
                        bad += usize::from(r.is_none());
                        r
                    })
                    .take(crtp::thesis::MAX_PACKED_POSITIONS)
                    .collect::<ArrayVec<_, { crtp::thesis::MAX_PACKED_POSITIONS }>>();
                if items.is_empty() {
                    return (None, bad);
                }
                return (
                    Message::ThesisCommander(ThesisCommander::PositionPacked { items })
                        .to_bytes()
                        .ok(),
                    bad,
                );
            }
        };
        (Message::Localization(msg).to_bytes().ok(), bad)
    }
}

/// `[x, y, z, w]` for a rotation of `yaw` about z.
fn yaw_quat(yaw: f32) -> [f32; 4] {
    let h = yaw * 0.5;
    [0.0, 0.0, h.sin(), h.cos()]
}

/// Which packets an emergency stop (and its watchdog keepalive) uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum EstopPacket {
    /// Supervisor port 9 (protocol ≥ 12).
    #[default]
    Supervisor,
    /// Localization generic types 3/4 (protocol < 12; deprecated on 12).
    Localization,
    /// Both, for a mixed fleet.
    Both,
}

/// Which CFs an emergency stop is for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum EstopTarget {
    One(CfId),
    All,
}

/// Adaptive polling bounds (module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PollConfig {
    pub min_interval: Duration,
    pub awaiting_reply_interval: Duration,
    pub busy_interval: Duration,
    pub idle_interval: Duration,
}

impl Default for PollConfig {
    fn default() -> Self {
        PollConfig {
            min_interval: Duration::from_millis(1),
            awaiting_reply_interval: Duration::from_millis(2),
            busy_interval: Duration::from_millis(10),
            idle_interval: Duration::from_millis(100),
        }
    }
}

/// Per-radio scheduling policy.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CoreConfig {
    /// The dongle can broadcast (from `RadioInfo::capabilities`); turned off by the core if a
    /// broadcast is refused as unsupported.
    pub broadcast: bool,
    /// The dongle is in inline mode: settings changes cost no control transfer.
    pub inline_mode: bool,
    pub coalesce_window: Duration,
    pub estop_repeats: u8,
    pub estop_packet: EstopPacket,
    pub poll: PollConfig,
    pub affinity_slack: Duration,
    /// Back a CF off after this many consecutive failed exchanges…
    pub backoff_after_failures: u32,
    /// …by 1 ms, doubling per further failure, up to this.
    pub max_backoff: Duration,
    /// Wait this long after a lost link (or failed handshake) before reconnecting.
    pub reconnect_after: Duration,
    pub max_cfs: usize,
    /// Class-5 turns may run up to this many exchanges back to back while the CF still has
    /// traffic: the dongle is already on its address, so each costs no settings transfer
    /// (about 1 ms saved per exchange on a PA). A poll extends a turn only while an address
    /// change is deferred (`defer_switch_max`) or, outside inline mode, right after an ack
    /// that carried data (module docs, "Polling"). Also the longest run of send-only packets a
    /// CF's waiting request sits behind.
    pub burst: u8,
    /// Outside inline mode, while positions are being broadcast on this radio, class-5 work
    /// for a CF other than the one the dongle is addressed to for its class-5 turn waits for
    /// the next broadcast (after which the dongle must change address anyway), unless that
    /// CF's last exchange is older than this. `Duration::ZERO` turns the deferral off. See the
    /// module docs, "Address changes".
    pub defer_switch_max: Duration,
    /// In inline mode, a packed computation state that no packet in a CF's send-only queue can
    /// join waits up to this long (from the first decision that saw it) for its partner, so
    /// that one exchange carries both neighbours' states (module docs, "Computation
    /// packing"). Outside inline mode nothing waits. `Duration::ZERO`: nothing waits.
    pub pack_hold: Duration,
}

impl Default for CoreConfig {
    fn default() -> Self {
        CoreConfig {
            broadcast: true,
            inline_mode: false,
            coalesce_window: Duration::from_millis(2),
            estop_repeats: 5,
            estop_packet: EstopPacket::Supervisor,
            poll: PollConfig::default(),
            affinity_slack: Duration::from_millis(3),
            backoff_after_failures: 3,
            max_backoff: Duration::from_millis(50),
            reconnect_after: Duration::from_millis(500),
            max_cfs: 64,
            burst: 8,
            defer_switch_max: Duration::from_millis(50),
            pack_hold: PACK_HOLD,
        }
    }
}

/// The default [`CfConfig::setpoint_keepalive`]: on an acked link (a Crazyradio, the simulated
/// radio) Safelink re-sends a setpoint that was not acked, so 100 ms leaves five periods
/// before the commander watchdog's 500 ms, each with many retries (docs/daemon.md, "Re-sends
/// under loss").
pub const SETPOINT_KEEPALIVE: Duration = Duration::from_millis(100);
/// The default [`CfConfig::setpoint_min_interval`]. Both firmwares fly a position setpoint in
/// a 100 Hz loop (the thesis core's outer loop, the stock position controller), so a setpoint
/// fresher than the last one sent by less than a period is not flown any sooner; but every
/// exchange costs the radio's other CFs air time, and on a PA two address changes. A session
/// that moves its setpoint on every pose and every tick (a landing ramp: 200 Hz) took so much
/// that a neighbour restarting its link drained its on-board queue at about 100 packets/s and
/// its startup timed out (chaos seed 625). 8 ms, not 10, so that a 100 Hz stream whose ticks
/// jitter by up to 2 ms goes out undelayed.
pub const SETPOINT_MIN_INTERVAL: Duration = Duration::from_millis(8);
/// [`CfConfig::setpoint_keepalive`] on a link without acknowledgements (`udp://`): nothing is
/// retried, so only re-sends survive loss. At 30 % uplink loss, 500 ms / 25 ms = 20 re-sends
/// must all be lost to trip the 500 ms watchdog: 0.3^20 ≈ 3.5e-11 (at 100 ms, 0.3^5 ≈ 2.4e-3:
/// about once a minute).
pub const SETPOINT_KEEPALIVE_UNACKED: Duration = Duration::from_millis(25);

/// One Crazyflie's configuration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CfConfig {
    pub target: Target,
    pub link: LinkConfig,
    pub position_format: PositionFormat,
    /// Re-send the latest setpoint at least this often (the firmware's commander watchdog
    /// levels out after 500 ms without one).
    pub setpoint_keepalive: Duration,
    /// Send a fresh setpoint no sooner than this after the last one sent; one that comes
    /// sooner waits in the slot (latest wins, so a newer one meanwhile replaces it).
    pub setpoint_min_interval: Duration,
    /// Send the emergency-stop watchdog keepalive this often (the firmware stops after 1 s
    /// without one once armed by the first); `None`: never arm it.
    pub estop_watchdog: Option<Duration>,
    /// Log blocks or computation are active: poll at least at the busy rate.
    pub downlink_busy: bool,
    /// Send-only FIFO capacity (drop-oldest when full).
    pub send_only_capacity: usize,
    /// Request queue capacity (a request beyond it fails with `Busy`).
    pub request_capacity: usize,
}

impl CfConfig {
    pub fn new(target: Target) -> CfConfig {
        CfConfig {
            target,
            link: LinkConfig::default(),
            position_format: PositionFormat::default(),
            setpoint_keepalive: SETPOINT_KEEPALIVE,
            setpoint_min_interval: SETPOINT_MIN_INTERVAL,
            estop_watchdog: None,
            downlink_busy: false,
            send_only_capacity: 32,
            request_capacity: 16,
        }
    }
}

/// A predicate over a reply's payload.
pub type PayloadPredicate = Arc<dyn Fn(&[u8]) -> bool + Send + Sync>;

/// How to recognise a request's reply: port and channel, plus a payload prefix or a predicate
/// over the payload.
#[derive(Clone)]
pub enum ReplyMatcher {
    Prefix {
        port: Port,
        channel: Channel,
        prefix: ArrayVec<u8, { crtp::MAX_PAYLOAD }>,
    },
    Custom {
        port: Port,
        channel: Channel,
        matches: PayloadPredicate,
    },
}

impl core::fmt::Debug for ReplyMatcher {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            ReplyMatcher::Prefix {
                port,
                channel,
                prefix,
            } => write!(f, "Prefix({port:?}, {channel:?}, {prefix:02x?})"),
            ReplyMatcher::Custom { port, channel, .. } => {
                write!(f, "Custom({port:?}, {channel:?})")
            }
        }
    }
}

impl ReplyMatcher {
    /// A reply on the request's own port and channel whose payload starts with the request's
    /// first `n` payload bytes (the common CRTP shape: replies echo the command byte).
    pub fn echo_prefix(request: &[u8], n: usize) -> Option<ReplyMatcher> {
        let (&h, payload) = request.split_first()?;
        let header = crtp::Header::from_byte(h);
        Some(ReplyMatcher::Prefix {
            port: header.port,
            channel: header.channel,
            prefix: payload
                .iter()
                .copied()
                .take(n.min(crtp::MAX_PAYLOAD))
                .collect(),
        })
    }

    /// `frame`: header (link bits ignored) and payload.
    pub fn matches(&self, frame: &[u8]) -> bool {
        let Some((&h, payload)) = frame.split_first() else {
            return false;
        };
        let header = crtp::Header::from_byte(h);
        match self {
            ReplyMatcher::Prefix {
                port,
                channel,
                prefix,
            } => header.port == *port && header.channel == *channel && payload.starts_with(prefix),
            ReplyMatcher::Custom {
                port,
                channel,
                matches,
            } => header.port == *port && header.channel == *channel && matches(payload),
        }
    }
}

/// Reply timeout and retries for one request.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RequestOptions {
    /// From the uplink ack to the reply (counted from the latest other downlink packet while
    /// the CF's queue drains: module docs, "Requests").
    pub timeout: Duration,
    /// Sends after the first one, on timeout.
    pub retries: u8,
}

impl Default for RequestOptions {
    fn default() -> Self {
        RequestOptions {
            timeout: Duration::from_millis(100),
            retries: 3,
        }
    }
}

/// Why a request failed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum RequestError {
    #[error("no reply after {attempts} attempt(s)")]
    Timeout { attempts: u8 },
    #[error("the request queue of this Crazyflie is full")]
    Busy,
    #[error("no such Crazyflie on this radio")]
    UnknownCf,
    #[error("the radio link to the Crazyflie was lost")]
    LinkLost,
    #[error("the Crazyflie was removed")]
    Removed,
    #[error("the scheduler stopped")]
    Shutdown,
    #[error("invalid request packet: {0}")]
    Invalid(&'static str),
}

/// Why the core refused a command.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum CoreError {
    #[error("Crazyflie {0:?} is already on this radio")]
    Duplicate(CfId),
    #[error("this radio already schedules {0} Crazyflies")]
    Full(usize),
    #[error("no Crazyflie {0:?} on this radio")]
    UnknownCf(CfId),
    #[error("invalid packet: {0}")]
    InvalidPacket(&'static str),
}

/// What the caller should do next.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Action {
    /// A unicast exchange (acks on); report the [`AckReply`].
    Exchange {
        cf: CfId,
        target: Target,
        bytes: Frame,
    },
    /// One no-ack packet.
    Broadcast {
        target: BroadcastTarget,
        bytes: Frame,
    },
    /// Two equal-length no-ack packets (one USB transfer in legacy mode).
    BroadcastPair {
        target: BroadcastTarget,
        a: Frame,
        b: Frame,
    },
    /// Nothing to send before `until` (unless an input arrives first).
    Idle { until: Duration },
}

/// The outcome of the last [`Action`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ActionResult {
    Exchange(Result<AckReply, RadioError>),
    Broadcast(Result<(), RadioError>),
}

/// Output for the caller.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Event {
    /// A downlink packet not consumed by a request (header link bits cleared by Safelink).
    Downlink {
        cf: CfId,
        packet: Frame,
    },
    RequestDone {
        cf: CfId,
        id: RequestId,
        result: Result<Frame, RequestError>,
    },
    Link {
        cf: CfId,
        event: LinkEvent,
    },
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Work {
    Handshake,
    Position { t_mocap: Duration },
    Setpoint { keepalive: bool },
    Watchdog,
    Estop,
    Request(RequestId),
    SendOnly,
    Poll,
}

impl Work {
    /// The priority class (module docs); lower goes first.
    fn class(self) -> u8 {
        match self {
            Work::Estop | Work::Position { .. } => 3,
            Work::Setpoint { .. } | Work::Watchdog => 4,
            Work::Handshake | Work::Request(_) | Work::SendOnly | Work::Poll => 5,
        }
    }
}

#[derive(Debug, Clone)]
struct PendingRequest {
    id: RequestId,
    packet: Frame,
    matcher: ReplyMatcher,
    options: RequestOptions,
    /// Attempts used: one per send, and one per timeout a draining queue made its wait last.
    attempts: u8,
    /// Times it went on the air (what a timeout reports).
    sent: u8,
}

#[derive(Debug, Clone)]
struct AwaitingReply {
    req: PendingRequest,
    /// Set when the uplink was acked; moved on while the CF's queue drains (module docs,
    /// "Requests").
    deadline: Option<Duration>,
    /// When the uplink was acked.
    acked_at: Option<Duration>,
    /// An ack since then came back without a downlink packet: the CF's queue was empty, so
    /// the reply is behind nothing any more.
    drained: bool,
}

impl AwaitingReply {
    /// The latest its deadline may be moved to: the time its own attempt and the retries it
    /// has left would have taken, counted from its ack.
    fn budget_end(&self) -> Option<Duration> {
        let left = u32::from(self.req.options.retries)
            .saturating_add(2)
            .saturating_sub(u32::from(self.req.attempts))
            .max(1);
        self.acked_at
            .map(|t| t + self.req.options.timeout.saturating_mul(left))
    }

    /// A downlink packet that is not its reply came: the reply may be queued on board behind
    /// it, so the timeout counts from this packet (within [`AwaitingReply::budget_end`]).
    fn queue_moved(&mut self, now: Duration) {
        if self.drained {
            return;
        }
        if let (Some(d), Some(end)) = (self.deadline, self.budget_end()) {
            self.deadline = Some(d.max((now + self.req.options.timeout).min(end)));
        }
    }

    /// The attempts its wait has used up at `now`: one per timeout since its ack, at least
    /// the one it was sent as.
    fn attempts_used(&self, now: Duration) -> u8 {
        let Some(acked) = self.acked_at else {
            return self.req.attempts;
        };
        let timeout = self.req.options.timeout.as_nanos().max(1);
        let waited = now.saturating_sub(acked).as_nanos();
        let periods = waited.div_ceil(timeout).max(1);
        let extra = u8::try_from(periods - 1).unwrap_or(u8::MAX);
        self.req.attempts.saturating_add(extra)
    }
}

#[derive(Debug)]
struct CfState {
    config: CfConfig,
    link: Safelink,
    link_down_at: Option<Duration>,
    /// The last exchange was not acked: the link will resend these bytes, for this work.
    resend: Option<Work>,
    position: Option<Position>,
    position_fresh: bool,
    position_arrived: Duration,
    setpoint: Option<Frame>,
    setpoint_fresh: bool,
    setpoint_arrived: Duration,
    setpoint_last_sent: Option<Duration>,
    watchdog_last_sent: Option<Duration>,
    estopped: bool,
    /// Bounded by `config.send_only_capacity`; when full the oldest packet is dropped.
    send_only: VecDeque<Frame>,
    /// The send-only queue's head is a packet of packed states with room for more that no
    /// queued packet can join: it may wait for a partner ([`CoreConfig::pack_hold`]).
    lone_head: bool,
    /// When a decision first saw `lone_head` (the hold runs from then).
    lone_since: Option<Duration>,
    /// Bounded by `config.request_capacity`; when full a new request fails with `Busy`.
    requests: VecDeque<PendingRequest>,
    /// At most one per port, so at most 16.
    awaiting: Vec<AwaitingReply>,
    last_exchange: Option<Duration>,
    poll_interval: Duration,
    busy_until: Duration,
    consecutive_failures: u32,
    not_before: Duration,
    /// Send-only packets emitted in a row while a request waited (see class 5).
    send_only_streak: u8,
    /// In a broadcast group (`Core::groups`): its positions go by broadcast, not unicast.
    broadcast_member: bool,
    /// The last acked exchange brought a downlink packet: more may be queued (see class 5).
    downlink_pending: bool,
    stats: CfStats,
}

impl CfState {
    /// Drop everything waiting to go out to this CF, as when its link is lost or restarted:
    /// the frame to resend, the setpoint slot (nothing from before may spin up a vehicle that
    /// restarted meanwhile) and the send-only queue (counted as dropped).
    fn forget_output(&mut self) {
        self.resend = None;
        self.setpoint = None;
        self.setpoint_fresh = false;
        self.setpoint_last_sent = None;
        self.stats.send_only_dropped += self.send_only.len() as u64;
        self.send_only.clear();
        self.send_only_streak = 0;
        self.queue_changed();
    }

    /// Keep `lone_head` true to the queue.
    fn queue_changed(&mut self) {
        self.lone_head = head_partner(&self.send_only) == Some(None);
        if !self.lone_head {
            self.lone_since = None;
        }
    }

    /// The lone packed state waits for its partner at `now` (module docs, "Computation
    /// packing").
    fn held(&self, now: Duration, hold: Duration) -> bool {
        self.lone_head && !hold.is_zero() && self.lone_since.is_none_or(|t| now < t + hold)
    }

    fn poll_cap(&self, now: Duration, p: &PollConfig) -> Duration {
        if !self.awaiting.is_empty() {
            p.awaiting_reply_interval
        } else if self.config.downlink_busy || now < self.busy_until {
            p.busy_interval
        } else {
            p.idle_interval
        }
    }

    fn poll_due(&self, now: Duration, p: &PollConfig) -> Duration {
        let iv = self.poll_interval.min(self.poll_cap(now, p));
        self.last_exchange.map_or(Duration::ZERO, |t| t + iv)
    }

    fn setpoint_due(&self) -> Option<(Duration, bool)> {
        self.setpoint.as_ref()?;
        if self.setpoint_fresh {
            let due = self.setpoint_last_sent.map_or(self.setpoint_arrived, |t| {
                self.setpoint_arrived
                    .max(t + self.config.setpoint_min_interval)
            });
            return Some((due, false));
        }
        let last = self.setpoint_last_sent?;
        Some((last + self.config.setpoint_keepalive, true))
    }

    fn watchdog_due(&self) -> Option<Duration> {
        let period = self.config.estop_watchdog?;
        if self.estopped {
            return None;
        }
        Some(
            self.watchdog_last_sent
                .map_or(Duration::ZERO, |t| t + period),
        )
    }

    fn sendable_request(&self) -> Option<usize> {
        self.requests.iter().position(|r| {
            let port = crtp::Header::from_byte(r.packet.first().copied().unwrap_or(0)).port;
            !self.awaiting.iter().any(|a| {
                crtp::Header::from_byte(a.req.packet.first().copied().unwrap_or(0)).port == port
            })
        })
    }

    /// A request's reply may be queued on board behind other packets: its uplink was acked
    /// and no ack since has come back empty (module docs, "Requests").
    fn reply_behind_queue(&self) -> bool {
        self.awaiting
            .iter()
            .any(|a| a.acked_at.is_some() && !a.drained)
    }

    fn connected(&self) -> bool {
        self.link.state() == LinkState::Connected
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
struct GroupKey {
    channel: RadioChannel,
    rate: DataRate,
    format: PackedFormat,
}

/// One planned broadcast action: one or two packets' worth of CF ids.
#[derive(Debug, Clone)]
struct Planned {
    key: GroupKey,
    chunks: ArrayVec<Vec<CfId>, 2>,
}

#[derive(Debug, Clone)]
enum EstopStep {
    Broadcast(BroadcastTarget, Frame),
    /// Through the CF's link; the index picks one of `estop_packets`.
    Unicast(CfId, usize),
    /// Outside the link (not connected): the packet with the up bit set or clear, so that one
    /// of the two is new to the Crazyflie whatever its Safelink counter.
    Raw(CfId, bool, usize),
}

#[derive(Debug)]
enum InFlight {
    Unicast {
        cf: CfId,
        work: Work,
        raw: bool,
    },
    Broadcast {
        positions: Vec<(CfId, Duration)>,
        packets: u8,
        estop: bool,
    },
}

/// The dongle settings the schedule implies, for the control-transfer estimate.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Tuned {
    channel: RadioChannel,
    rate: DataRate,
    address: Address,
    ack: bool,
}

/// See the module docs.
#[derive(Debug)]
pub struct Core {
    config: CoreConfig,
    cfs: BTreeMap<CfId, CfState>,
    in_flight: Option<InFlight>,
    /// Bounded by `ESTOP_STEP_CAPACITY`.
    estop_steps: VecDeque<EstopStep>,
    /// At most one entry per group per plan; refilled only when empty.
    planned: VecDeque<Planned>,
    /// The broadcast groups, key → members. Membership depends only on the CFs' configs and
    /// `config.broadcast`, so it is rebuilt when those change (`regroup`), not per decision.
    groups: BTreeMap<GroupKey, Vec<CfId>>,
    /// Class-5 round: CFs served in the current round.
    served: BTreeSet<CfId>,
    /// The class-5 turn in progress: whose, and how many exchanges so far.
    turn: Option<(CfId, u8)>,
    tuned: Option<Tuned>,
    /// When positions were last broadcast (not estops).
    last_position_broadcast: Option<Duration>,
    /// Bounded by `EVENT_CAPACITY`, drop-oldest.
    events: VecDeque<Event>,
    next_request: u64,
    stats: RadioSchedStats,
    /// Between [`Core::radio_lost`] and [`Core::radio_back`].
    radio_down: bool,
}

fn ts(now: Duration) -> Timestamp {
    Timestamp::from_micros(u64::try_from(now.as_micros()).unwrap_or(u64::MAX))
}

fn to_bytes(m: Message) -> Option<Frame> {
    m.to_bytes().ok()
}

impl Core {
    pub fn new(config: CoreConfig) -> Core {
        Core {
            config,
            cfs: BTreeMap::new(),
            in_flight: None,
            estop_steps: VecDeque::new(),
            planned: VecDeque::new(),
            groups: BTreeMap::new(),
            served: BTreeSet::new(),
            turn: None,
            tuned: None,
            last_position_broadcast: None,
            events: VecDeque::new(),
            next_request: 0,
            stats: RadioSchedStats::default(),
            radio_down: false,
        }
    }

    /// The dongle is gone: every link is lost at once (module docs, "The dongle gone").
    /// Idempotent. The outcome of an action in flight is dropped.
    pub fn radio_lost(&mut self, now: Duration) {
        if self.radio_down {
            return;
        }
        self.radio_down = true;
        self.stats.unplugs += 1;
        self.stats.unplugged = true;
        self.in_flight = None;
        self.planned.clear();
        self.served.clear();
        self.turn = None;
        // What the dongle's registers will hold when it is back is not known.
        self.tuned = None;
        let mut done = Vec::new();
        for (&id, cf) in self.cfs.iter_mut() {
            cf.link_down_at = Some(now);
            cf.position_fresh = false;
            cf.forget_output();
            fail_all(cf, id, RequestError::LinkLost, &mut done);
        }
        for (cf, id, result) in done {
            self.push_event(Event::RequestDone { cf, id, result });
        }
    }

    /// The dongle is open again: every link starts afresh (module docs). No-op unless
    /// [`Core::radio_lost`] came first.
    pub fn radio_back(&mut self, now: Duration) {
        if !self.radio_down {
            return;
        }
        self.radio_down = false;
        self.stats.replugs += 1;
        self.stats.unplugged = false;
        for cf in self.cfs.values_mut() {
            cf.link = Safelink::new(cf.config.link, ts(now));
            cf.link_down_at = None;
            cf.consecutive_failures = 0;
            cf.not_before = Duration::ZERO;
            cf.last_exchange = None;
            cf.watchdog_last_sent = None;
            cf.poll_interval = self.config.poll.min_interval;
        }
    }

    /// Start one CF's link afresh, as after a lost link: a new Safelink handshake, its
    /// requests failed with `LinkLost`, its setpoint slot and send-only queue emptied (nothing
    /// from before may spin up a vehicle that restarted meanwhile). Counted in
    /// `CfStats::link_restarts`. The session asks for it when its Crazyflie has gone quiet
    /// while the link still reads up: a Crazyflie that rebooted starts with Safelink off and
    /// would never be heard again through the old sequence bits.
    pub fn restart_link(&mut self, now: Duration, id: CfId) -> Result<(), CoreError> {
        let cf = self.cfs.get_mut(&id).ok_or(CoreError::UnknownCf(id))?;
        cf.stats.link_restarts += 1;
        cf.link = Safelink::new(cf.config.link, ts(now));
        cf.link_down_at = None;
        cf.consecutive_failures = 0;
        cf.not_before = Duration::ZERO;
        cf.forget_output();
        let mut done = Vec::new();
        fail_all(cf, id, RequestError::LinkLost, &mut done);
        for (cf, id, result) in done {
            self.push_event(Event::RequestDone { cf, id, result });
        }
        Ok(())
    }

    /// Between [`Core::radio_lost`] and [`Core::radio_back`].
    pub fn radio_down(&self) -> bool {
        self.radio_down
    }

    pub fn config(&self) -> &CoreConfig {
        &self.config
    }

    pub fn cf_ids(&self) -> impl Iterator<Item = CfId> + '_ {
        self.cfs.keys().copied()
    }

    pub fn add_cf(&mut self, now: Duration, id: CfId, config: CfConfig) -> Result<(), CoreError> {
        if self.cfs.contains_key(&id) {
            return Err(CoreError::Duplicate(id));
        }
        if self.cfs.len() >= self.config.max_cfs {
            return Err(CoreError::Full(self.config.max_cfs));
        }
        let p = self.config.poll;
        self.cfs.insert(
            id,
            CfState {
                config,
                link: Safelink::new(config.link, ts(now)),
                link_down_at: None,
                resend: None,
                position: None,
                position_fresh: false,
                position_arrived: now,
                setpoint: None,
                setpoint_fresh: false,
                setpoint_arrived: now,
                setpoint_last_sent: None,
                watchdog_last_sent: None,
                estopped: false,
                send_only: VecDeque::new(),
                lone_head: false,
                lone_since: None,
                requests: VecDeque::new(),
                awaiting: Vec::new(),
                last_exchange: None,
                poll_interval: p.min_interval,
                busy_until: Duration::ZERO,
                consecutive_failures: 0,
                not_before: Duration::ZERO,
                send_only_streak: 0,
                broadcast_member: false,
                downlink_pending: false,
                stats: CfStats::default(),
            },
        );
        self.regroup();
        Ok(())
    }

    /// Forget a CF; its pending requests fail with `Removed`.
    pub fn remove_cf(&mut self, id: CfId) -> Result<(), CoreError> {
        let cf = self.cfs.remove(&id).ok_or(CoreError::UnknownCf(id))?;
        for r in cf
            .requests
            .into_iter()
            .chain(cf.awaiting.into_iter().map(|a| a.req))
        {
            self.push_event(Event::RequestDone {
                cf: id,
                id: r.id,
                result: Err(RequestError::Removed),
            });
        }
        self.served.remove(&id);
        self.regroup();
        Ok(())
    }

    /// Latest wins. A position older (by mocap time) than the last accepted one is refused.
    pub fn set_position(&mut self, now: Duration, id: CfId, p: Position) -> Result<(), CoreError> {
        let cf = self.cfs.get_mut(&id).ok_or(CoreError::UnknownCf(id))?;
        if self.radio_down {
            // Nobody to send it to; the next one after the replug is fresher anyway.
            return Ok(());
        }
        if cf.position.is_some_and(|old| p.t_mocap < old.t_mocap) {
            cf.stats.positions_stale += 1;
            return Ok(());
        }
        if cf.position_fresh {
            cf.stats.positions_superseded += 1;
        } else {
            cf.position_arrived = now;
        }
        cf.position = Some(p);
        cf.position_fresh = true;
        Ok(())
    }

    /// Latest wins: the setpoint slot holds one packet (already encoded by the session).
    pub fn set_setpoint(
        &mut self,
        now: Duration,
        id: CfId,
        packet: &[u8],
    ) -> Result<(), CoreError> {
        let frame = checked_frame(packet)?;
        let cf = self.cfs.get_mut(&id).ok_or(CoreError::UnknownCf(id))?;
        if cf.estopped || self.radio_down {
            // After a replug the session starts over; a setpoint kept from the outage could
            // spin up a vehicle whose firmware has cut its motors meanwhile.
            return Ok(());
        }
        if cf.setpoint_fresh {
            cf.stats.setpoints_superseded += 1;
        } else {
            cf.setpoint_arrived = now;
        }
        cf.setpoint = Some(frame);
        cf.setpoint_fresh = true;
        Ok(())
    }

    /// Stop streaming setpoints (after landing, or to hand over to the high-level commander).
    pub fn clear_setpoint(&mut self, id: CfId) -> Result<(), CoreError> {
        let cf = self.cfs.get_mut(&id).ok_or(CoreError::UnknownCf(id))?;
        cf.setpoint = None;
        cf.setpoint_fresh = false;
        Ok(())
    }

    /// Queue a packet to be sent once (UDP-like). FIFO, drop-oldest when full (counted).
    pub fn send_only(&mut self, id: CfId, packet: &[u8]) -> Result<(), CoreError> {
        let frame = checked_frame(packet)?;
        let cf = self.cfs.get_mut(&id).ok_or(CoreError::UnknownCf(id))?;
        if self.radio_down {
            cf.stats.send_only_dropped += 1;
            return Ok(());
        }
        if cf.send_only.len() >= cf.config.send_only_capacity.max(1) {
            cf.send_only.pop_front();
            cf.stats.send_only_dropped += 1;
        }
        cf.send_only.push_back(frame);
        cf.queue_changed();
        Ok(())
    }

    /// Queue a reliable request. Fails at once (as an [`Event::RequestDone`] too, so callers
    /// have one path) with `Busy` when the CF's request queue is full.
    pub fn request(
        &mut self,
        id: CfId,
        packet: &[u8],
        matcher: ReplyMatcher,
        options: RequestOptions,
    ) -> RequestId {
        let rid = RequestId(self.next_request);
        self.next_request += 1;
        let result = match (checked_frame(packet), self.cfs.get_mut(&id)) {
            (Err(_), _) => Err(RequestError::Invalid("empty or longer than 32 bytes")),
            (_, None) => Err(RequestError::UnknownCf),
            (Ok(_), Some(cf)) if self.radio_down => {
                cf.stats.requests_failed += 1;
                Err(RequestError::LinkLost)
            }
            (Ok(_), Some(cf)) if cf.requests.len() >= cf.config.request_capacity.max(1) => {
                cf.stats.requests_busy += 1;
                Err(RequestError::Busy)
            }
            (Ok(frame), Some(cf)) => {
                cf.requests.push_back(PendingRequest {
                    id: rid,
                    packet: frame,
                    matcher,
                    options,
                    attempts: 0,
                    sent: 0,
                });
                Ok(())
            }
        };
        if let Err(e) = result {
            self.push_event(Event::RequestDone {
                cf: id,
                id: rid,
                result: Err(e),
            });
        }
        rid
    }

    /// Top priority: the steps go out before anything else, repeated. A stopped CF gets no more
    /// setpoints or watchdog keepalives (the stop latches until reboot).
    pub fn emergency_stop(&mut self, target: EstopTarget) {
        let ids: Vec<CfId> = match target {
            EstopTarget::All => self.cfs.keys().copied().collect(),
            EstopTarget::One(id) if self.cfs.contains_key(&id) => vec![id],
            EstopTarget::One(_) => Vec::new(),
        };
        let mut groups: BTreeSet<(RadioChannel, DataRate)> = BTreeSet::new();
        for id in &ids {
            if let Some(cf) = self.cfs.get_mut(id) {
                cf.estopped = true;
                cf.setpoint = None;
                cf.setpoint_fresh = false;
                groups.insert((cf.config.target.channel, cf.config.target.rate));
            }
        }
        // A broadcast stops every vehicle on its channel, so it is used only for a channel
        // whose Crazyflies are all stopped (now or before); one CF among others gets unicasts
        // alone.
        groups.retain(|&(channel, rate)| {
            self.cfs.values().all(|cf| {
                cf.config.target.channel != channel || cf.config.target.rate != rate || cf.estopped
            })
        });
        let packets = self.estop_packets(false);
        let mut steps = Vec::new();
        for _ in 0..self.config.estop_repeats.max(1) {
            if self.config.broadcast {
                for &(channel, rate) in &groups {
                    for p in &packets {
                        steps.push(EstopStep::Broadcast(
                            BroadcastTarget { channel, rate },
                            p.clone(),
                        ));
                    }
                }
            }
            for &id in &ids {
                steps.extend((0..packets.len()).map(|i| EstopStep::Unicast(id, i)));
            }
        }
        // A new stop goes before older, repeating steps: the newest target is the one not yet
        // covered.
        for s in steps.into_iter().rev() {
            if self.estop_steps.len() >= ESTOP_STEP_CAPACITY {
                self.estop_steps.pop_back();
            }
            self.estop_steps.push_front(s);
        }
    }

    /// The stop (or watchdog keepalive) packets per `estop_packet`.
    fn estop_packets(&self, watchdog: bool) -> ArrayVec<Frame, 2> {
        let sup = if watchdog {
            Supervisor::EmergencyStopWatchdog {}
        } else {
            Supervisor::EmergencyStop {}
        };
        let loc = if watchdog {
            Localization::EmergencyStopWatchdog {}
        } else {
            Localization::EmergencyStop {}
        };
        let mut out = ArrayVec::new();
        let (s, l) = match self.config.estop_packet {
            EstopPacket::Supervisor => (true, false),
            EstopPacket::Localization => (false, true),
            EstopPacket::Both => (true, true),
        };
        if s {
            out.extend(to_bytes(Message::Supervisor(sup)));
        }
        if l {
            out.extend(to_bytes(Message::Localization(loc)));
        }
        out
    }

    /// The next event, oldest first.
    pub fn poll_event(&mut self) -> Option<Event> {
        self.events.pop_front()
    }

    fn push_event(&mut self, e: Event) {
        if self.events.len() >= EVENT_CAPACITY {
            self.events.pop_front();
            self.stats.events_dropped += 1;
        }
        self.events.push_back(e);
    }

    pub fn stats(&self, now: Duration) -> SchedulerStats {
        SchedulerStats {
            at: now,
            radio: self.stats.clone(),
            dongle: None,
            cfs: self
                .cfs
                .iter()
                .map(|(&id, cf)| {
                    let mut s = cf.stats.clone();
                    s.send_only_depth = cf.send_only.len();
                    s.request_depth = cf.requests.len() + cf.awaiting.len();
                    s.poll_interval = cf.poll_interval.min(cf.poll_cap(now, &self.config.poll));
                    s.link_state = Some(if self.radio_down {
                        // No ack since the dongle went: lost, whatever Safelink last saw.
                        LinkState::Lost {
                            reason: crtp::safelink::LossReason::Silence,
                        }
                    } else {
                        cf.link.state()
                    });
                    s.link = cf.link.stats();
                    (id, s)
                })
                .collect(),
        }
    }

    // -----------------------------------------------------------------------------------------
    // Deciding.

    /// What to do now. Call [`Core::handle_result`] after performing an `Exchange`,
    /// `Broadcast` or `BroadcastPair`; while one is outstanding this returns `Idle`.
    pub fn poll_action(&mut self, now: Duration) -> Action {
        if self.in_flight.is_some() {
            return Action::Idle { until: now };
        }
        if self.radio_down {
            return Action::Idle {
                until: now + MAX_IDLE,
            };
        }
        self.housekeeping(now);
        if let Some(a) = self.next_estop(now).or_else(|| self.next_broadcast(now)) {
            // The dongle leaves the CF's address: a burst would save nothing any more.
            self.turn = None;
            return a;
        }
        if let Some(a) = self.next_unicast(now) {
            return a;
        }
        Action::Idle {
            until: self.next_wakeup(now),
        }
    }

    fn housekeeping(&mut self, now: Duration) {
        let mut done = Vec::new();
        let mut events = Vec::new();
        for (&id, cf) in self.cfs.iter_mut() {
            // Reconnect a lost link after a pause.
            if cf.link.state().is_terminal() {
                let down = *cf.link_down_at.get_or_insert(now);
                if now >= down + self.config.reconnect_after {
                    cf.link = Safelink::new(cf.config.link, ts(now));
                    cf.link_down_at = None;
                    cf.resend = None;
                    cf.consecutive_failures = 0;
                }
                continue;
            }
            if cf.lone_head && cf.lone_since.is_none() {
                cf.lone_since = Some(now);
            }
            cf.link.handle_timeout(ts(now));
            while let Some(ev) = cf.link.poll_event() {
                events.push((id, ev));
            }
            if cf.link.state().is_terminal() {
                cf.link_down_at = Some(now);
                cf.resend = None;
                fail_all(cf, id, RequestError::LinkLost, &mut done);
                continue;
            }
            // Reply timeouts: retry (same packet, to the front) or fail.
            let mut i = 0;
            while i < cf.awaiting.len() {
                let expired = cf
                    .awaiting
                    .get(i)
                    .and_then(|a| a.deadline)
                    .is_some_and(|d| now >= d);
                if !expired {
                    i += 1;
                    continue;
                }
                let a = cf.awaiting.swap_remove(i);
                let used = a.attempts_used(now);
                let mut req = a.req;
                // A wait moved on by a draining queue spent the retries it lasted.
                req.attempts = used;
                if req.attempts <= req.options.retries {
                    cf.stats.request_retries += 1;
                    cf.requests.push_front(req);
                } else {
                    cf.stats.request_timeouts += 1;
                    let attempts = req.sent;
                    req.attempts = 0;
                    req.sent = 0;
                    done.push((id, req.id, Err(RequestError::Timeout { attempts })));
                }
            }
        }
        for (cf, event) in events {
            self.push_event(Event::Link { cf, event });
        }
        for (cf, id, result) in done {
            self.push_event(Event::RequestDone { cf, id, result });
        }
    }

    fn next_estop(&mut self, now: Duration) -> Option<Action> {
        while let Some(step) = self.estop_steps.pop_front() {
            match step {
                EstopStep::Broadcast(target, bytes) => {
                    if !self.config.broadcast {
                        continue;
                    }
                    self.stats.estop_broadcasts += 1;
                    self.in_flight = Some(InFlight::Broadcast {
                        positions: Vec::new(),
                        packets: 1,
                        estop: true,
                    });
                    self.tune_broadcast(target);
                    return Some(Action::Broadcast { target, bytes });
                }
                EstopStep::Unicast(id, i) => {
                    let Some(cf) = self.cfs.get_mut(&id) else {
                        continue;
                    };
                    if !cf.connected() {
                        for up in [true, false] {
                            self.estop_steps.push_front(EstopStep::Raw(id, up, i));
                        }
                        continue;
                    }
                    if let Some(work) = cf.resend {
                        // The link must repeat its un-acked bytes first; then the stop.
                        self.estop_steps.push_front(EstopStep::Unicast(id, i));
                        return self.emit_link(now, id, work, None);
                    }
                    let packet = self.estop_packets(false).into_iter().nth(i)?;
                    return self.emit_link(now, id, Work::Estop, Some(packet));
                }
                EstopStep::Raw(id, up, i) => {
                    let Some(cf) = self.cfs.get(&id) else {
                        continue;
                    };
                    let target = cf.config.target;
                    let Some(mut bytes) = self.estop_packets(false).into_iter().nth(i) else {
                        continue;
                    };
                    if let Some(h) = bytes.first_mut() {
                        *h = (*h & 0xF3) | if up { 0x08 } else { 0 };
                    }
                    self.in_flight = Some(InFlight::Unicast {
                        cf: id,
                        work: Work::Estop,
                        raw: true,
                    });
                    self.tune_unicast(target);
                    return Some(Action::Exchange {
                        cf: id,
                        target,
                        bytes,
                    });
                }
            }
        }
        None
    }

    /// Rebuild the broadcast groups and each CF's membership flag. Called when a CF is added
    /// or removed and when broadcasting is turned off; O(CFs · log CFs).
    fn regroup(&mut self) {
        self.groups = self.compute_groups();
        for cf in self.cfs.values_mut() {
            cf.broadcast_member = false;
        }
        for id in self.groups.values().flatten() {
            if let Some(cf) = self.cfs.get_mut(id) {
                cf.broadcast_member = true;
            }
        }
    }

    /// Broadcast groups: key → members (ids), for CFs that can be broadcast to.
    fn compute_groups(&self) -> BTreeMap<GroupKey, Vec<CfId>> {
        let mut groups: BTreeMap<GroupKey, Vec<CfId>> = BTreeMap::new();
        if !self.config.broadcast {
            return groups;
        }
        for (&id, cf) in &self.cfs {
            if let Some(format) = cf.config.position_format.packed() {
                let key = GroupKey {
                    channel: cf.config.target.channel,
                    rate: cf.config.target.rate,
                    format,
                };
                groups.entry(key).or_default().push(id);
            }
        }
        // Items are keyed by address low byte: a CF whose low byte another member shares would
        // take that member's item as its own, so neither can be broadcast to; both go unicast.
        for members in groups.values_mut() {
            let mut count: BTreeMap<u8, usize> = BTreeMap::new();
            for id in members.iter() {
                if let Some(cf) = self.cfs.get(id) {
                    *count
                        .entry(cf.config.target.address.low_byte())
                        .or_default() += 1;
                }
            }
            members.retain(|id| {
                self.cfs
                    .get(id)
                    .is_some_and(|cf| count.get(&cf.config.target.address.low_byte()) == Some(&1))
            });
        }
        groups.retain(|_, m| m.len() >= 2);
        groups
    }

    fn next_broadcast(&mut self, now: Duration) -> Option<Action> {
        if self.planned.is_empty() {
            self.plan_broadcasts(now);
        }
        while let Some(plan) = self.planned.pop_front() {
            let target = BroadcastTarget {
                channel: plan.key.channel,
                rate: plan.key.rate,
            };
            let mut frames: ArrayVec<(Frame, Vec<(CfId, Duration)>), 2> = ArrayVec::new();
            for chunk in &plan.chunks {
                let mut items = Vec::new();
                let mut carried = Vec::new();
                for id in chunk {
                    let Some(cf) = self.cfs.get_mut(id) else {
                        continue;
                    };
                    let Some(p) = cf.position.filter(|_| cf.position_fresh) else {
                        continue;
                    };
                    cf.position_fresh = false;
                    items.push((cf.config.target.address.low_byte(), p));
                    carried.push((*id, p.t_mocap));
                }
                let (frame, bad) = plan.key.format.encode(&items);
                if bad > 0 {
                    // Which ones failed is not worth tracking exactly: count them on the CFs
                    // whose positions were not finite or out of range.
                    carried.retain(|(id, _)| {
                        let ok =
                            self.cfs.get(id).and_then(|c| c.position).is_some_and(|p| {
                                PackedPosition::from_m(0, [p.x, p.y, p.z]).is_ok()
                            });
                        if !ok {
                            if let Some(c) = self.cfs.get_mut(id) {
                                c.stats.positions_dropped += 1;
                            }
                        }
                        ok
                    });
                }
                if let Some(f) = frame {
                    frames.push((f, carried));
                }
            }
            let mut it = frames.into_iter();
            let Some((a, mut carried)) = it.next() else {
                continue;
            };
            let action = match it.next() {
                Some((b, more)) if a.len() == b.len() && a.len() >= MIN_PAIR_LEN => {
                    carried.extend(more);
                    self.stats.broadcast_pairs += 1;
                    Action::BroadcastPair { target, a, b }
                }
                Some((b, more)) => {
                    // Unequal after encoding (an item was dropped): the second goes alone next.
                    let ids: Vec<CfId> = more.iter().map(|(id, _)| *id).collect();
                    for (id, _) in &more {
                        if let Some(cf) = self.cfs.get_mut(id) {
                            cf.position_fresh = true;
                        }
                    }
                    let _ = b;
                    let mut chunks = ArrayVec::new();
                    chunks.push(ids);
                    self.planned.push_front(Planned {
                        key: plan.key,
                        chunks,
                    });
                    Action::Broadcast { target, bytes: a }
                }
                None => Action::Broadcast { target, bytes: a },
            };
            let packets = if matches!(action, Action::BroadcastPair { .. }) {
                2
            } else {
                1
            };
            self.in_flight = Some(InFlight::Broadcast {
                positions: carried,
                packets,
                estop: false,
            });
            self.last_position_broadcast = Some(now);
            self.tune_broadcast(target);
            return Some(action);
        }
        None
    }

    /// Plan every group that is ready: all members with a position have a fresh one, or the
    /// oldest fresh one has waited the coalescing window.
    fn plan_broadcasts(&mut self, now: Duration) {
        // Taken for the loop (it pushes to `self.planned`) and put back after it.
        let groups = std::mem::take(&mut self.groups);
        for (&key, members) in &groups {
            let mut fresh = Vec::new();
            let mut stale_holders = 0;
            let mut oldest = None::<Duration>;
            for id in members {
                if let Some(cf) = self.cfs.get(id) {
                    if cf.position.is_none() {
                        continue;
                    }
                    if cf.position_fresh {
                        fresh.push(*id);
                        oldest = Some(
                            oldest.map_or(cf.position_arrived, |o| o.min(cf.position_arrived)),
                        );
                    } else {
                        stale_holders += 1;
                    }
                }
            }
            let Some(oldest) = oldest else {
                continue;
            };
            if stale_holders > 0 && now < oldest + self.config.coalesce_window {
                continue;
            }
            // Spread n items evenly over k = ceil(n / per) packets, then pair equal ones.
            let per = key.format.per_packet();
            let n = fresh.len();
            let k = n.div_ceil(per);
            let (base, extra) = (n / k, n % k);
            let mut chunks: Vec<Vec<CfId>> = Vec::new();
            let mut it = fresh.into_iter();
            for i in 0..k {
                let size = base + usize::from(i < extra);
                chunks.push(it.by_ref().take(size).collect());
            }
            let mut i = 0;
            while i < chunks.len() {
                let mut pair = ArrayVec::new();
                let len = |c: &Vec<CfId>| key.format.packet_len(c.len());
                let this = chunks.get(i).cloned().unwrap_or_default();
                let next_pairs = chunks
                    .get(i + 1)
                    .is_some_and(|n| len(n) == len(&this) && len(&this) >= MIN_PAIR_LEN);
                pair.push(this);
                if next_pairs {
                    pair.push(chunks.get(i + 1).cloned().unwrap_or_default());
                    i += 2;
                } else {
                    i += 1;
                }
                self.planned.push_back(Planned { key, chunks: pair });
            }
        }
        self.groups = groups;
    }

    fn next_unicast(&mut self, now: Duration) -> Option<Action> {
        let here = self.tuned.map(|t| (t.channel, t.rate));
        let slack = self.config.affinity_slack;
        let poll = self.config.poll;
        let turn = self.turn;
        let burst = self.config.burst;
        let hold = self.pack_hold();
        // May this CF's turn go on with a poll right after an ack that carried data? Only
        // where an address change costs a settings transfer (module docs, "Polling").
        let drains = |id: CfId, cf: &CfState| {
            !self.config.inline_mode
                && cf.downlink_pending
                && turn.is_some_and(|(t, n)| t == id && n < burst)
        };
        // Classes 3-4: EDF with channel affinity; class 5 collected for the round robin.
        let mut urgent: Vec<(u8, Duration, bool, CfId, Work)> = Vec::new();
        let mut class5: Vec<(CfId, bool, Work)> = Vec::new();
        for (&id, cf) in &self.cfs {
            if cf.link.state().is_terminal() || now < cf.not_before {
                continue;
            }
            let same = here == Some((cf.config.target.channel, cf.config.target.rate));
            if matches!(cf.link.state(), LinkState::Handshaking { .. }) {
                class5.push((id, same, Work::Handshake));
                continue;
            }
            let mut cands: ArrayVec<(Duration, Work), 4> = ArrayVec::new();
            if let Some(w) = cf.resend {
                if w.class() <= 4 {
                    cands.push((Duration::ZERO, w));
                } else {
                    class5.push((id, same, w));
                    continue;
                }
            } else {
                if cf.position_fresh && !cf.broadcast_member {
                    if let Some(p) = cf.position {
                        cands.push((cf.position_arrived, Work::Position { t_mocap: p.t_mocap }));
                    }
                }
                if let Some((due, keepalive)) = cf.setpoint_due() {
                    cands.push((due, Work::Setpoint { keepalive }));
                }
                if let Some(due) = cf.watchdog_due() {
                    cands.push((due, Work::Watchdog));
                }
            }
            // Within a CF: class first, then due time.
            if let Some(&(due, w)) = cands
                .iter()
                .filter(|(d, _)| *d <= now)
                .min_by_key(|(d, w)| (w.class(), *d))
            {
                urgent.push((w.class(), due, same, id, w));
                continue;
            }
            // Class 5: send-only, then requests (unless send-only has had its run), then a
            // poll that is due.
            let request = cf
                .sendable_request()
                .and_then(|idx| cf.requests.get(idx))
                .map(|r| Work::Request(r.id));
            // A lone packed state waits for its partner (module docs, "Computation packing").
            let held = cf.held(now, hold);
            let send_only = (!cf.send_only.is_empty() && !held).then_some(Work::SendOnly);
            let yield_to_request = cf.send_only_streak >= self.config.burst.max(1);
            let work = match (send_only, request) {
                (Some(_), Some(r)) if yield_to_request => Some(r),
                (Some(s), _) => Some(s),
                (None, Some(r)) => Some(r),
                (None, None) => {
                    let draining = drains(id, cf);
                    let due = cf.poll_due(now, &poll) <= now || draining;
                    if held {
                        // The held state's own exchange is a poll, at most `pack_hold` away
                        // (shorter than every poll cap but a reply's): no exchange now that
                        // would carry nothing else. One that happens anyway (a poll while a
                        // reply is awaited; a drain poll, though a PA holds nothing) takes
                        // the state along.
                        (draining || (due && !cf.awaiting.is_empty())).then_some(Work::SendOnly)
                    } else {
                        due.then_some(Work::Poll)
                    }
                }
            };
            if let Some(w) = work {
                class5.push((id, same, w));
            }
        }
        if let Some(class) = urgent.iter().map(|u| u.0).min() {
            let in_class = urgent.iter().filter(|u| u.0 == class);
            let earliest = in_class.clone().min_by_key(|u| (u.1, u.3));
            let pick = match earliest {
                // Nobody has waited past the slack: stay on the dongle's channel if we can.
                Some(e) if now.saturating_sub(e.1) <= slack => in_class
                    .filter(|u| u.2)
                    .min_by_key(|u| (u.1, u.3))
                    .or(Some(e)),
                other => other,
            };
            if let Some(&(_, _, _, id, work)) = pick {
                // The dongle leaves the turn's CF (or stays on it: its turn goes on).
                if self.turn.is_some_and(|t| t.0 != id) {
                    self.turn = None;
                }
                return self.emit(now, id, work);
            }
        }
        if class5.is_empty() {
            return None;
        }
        // Address changes cost a control transfer and a broadcast is coming: stay on the CF the
        // dongle is addressed to, or wait for the broadcast, rather than pay for a switch now.
        if let Some(addressed) = self.switch_deferral(now) {
            let deferrable = |id: &CfId| {
                self.cfs.get(id).is_some_and(|cf| {
                    cf.config.target.address != addressed
                        && !cf.reply_behind_queue()
                        && cf
                            .last_exchange
                            .is_some_and(|t| now < t + self.config.defer_switch_max)
                })
            };
            if class5.iter().all(|(id, _, _)| {
                deferrable(id)
                    || self
                        .cfs
                        .get(id)
                        .is_some_and(|cf| cf.config.target.address == addressed)
            }) {
                let own = class5.iter().find(|(id, _, _)| !deferrable(id)).copied();
                let Some((id, _, w)) = own else {
                    self.stats.switches_deferred += 1;
                    return None;
                };
                // The same CF's turn goes on, past the burst: nobody else is served any sooner
                // by ending it, and the round robin resumes after the broadcast.
                let n = self.turn.filter(|t| t.0 == id).map_or(0, |t| t.1);
                self.turn = Some((id, n.saturating_add(1)));
                return self.emit(now, id, w);
            }
        }
        // A turn goes on while the CF has traffic and the burst allows (a poll counts as
        // traffic while the CF's queue is being drained).
        if let Some((last, n)) = self.turn {
            let draining = self.cfs.get(&last).is_some_and(|cf| drains(last, cf));
            let again = class5.iter().find(|(id, _, w)| {
                *id == last
                    && match w {
                        Work::Handshake => false,
                        Work::Poll => draining,
                        _ => true,
                    }
            });
            if let Some(&(id, _, w)) = again.filter(|_| n < self.config.burst) {
                self.turn = Some((id, n + 1));
                return self.emit(now, id, w);
            }
        }
        // Round robin: everyone with work once per round; the dongle's channel first.
        let mut unserved: Vec<&(CfId, bool, Work)> = class5
            .iter()
            .filter(|(id, _, _)| !self.served.contains(id))
            .collect();
        if unserved.is_empty() {
            self.served.clear();
            unserved = class5.iter().collect();
        }
        // Send-only before requests before polls; then the dongle's channel; then by id.
        let rank = |w: &Work| match w {
            Work::SendOnly => 0u8,
            Work::Poll => 2,
            _ => 1,
        };
        let pick = unserved
            .iter()
            .min_by_key(|(id, same, w)| (rank(w), !*same, *id))
            .map(|&&(id, _, w)| (id, w))?;
        self.served.insert(pick.0);
        self.turn = Some((pick.0, 1));
        self.emit(now, pick.0, pick.1)
    }

    /// The lone-state hold in force: [`CoreConfig::pack_hold`] in inline mode, none outside it
    /// (module docs, "Computation packing").
    fn pack_hold(&self) -> Duration {
        if self.config.inline_mode {
            self.config.pack_hold
        } else {
            Duration::ZERO
        }
    }

    /// The address the dongle is on, if class-5 switches away from it should wait for the next
    /// broadcast: settings changes cost a control transfer (not inline mode), the dongle is
    /// on the address of the CF whose class-5 turn it is, and positions were broadcast
    /// recently (another broadcast, and with it an address change, is coming anyway).
    ///
    /// Only the turn's CF keeps the dongle: one brought there by class 3–4 work (a setpoint)
    /// holds no turn. Deferring for it would wait for a broadcast whose next setpoint takes
    /// the dongle back again, so a CF with class-5 work got one exchange per
    /// `defer_switch_max` while a neighbour landed (a fresh setpoint every few ms), its
    /// downlink queue filled and its health reports stalled (chaos seeds 181, 324, 784).
    fn switch_deferral(&self, now: Duration) -> Option<Address> {
        if self.config.inline_mode || self.config.defer_switch_max.is_zero() {
            return None;
        }
        let recent = self
            .last_position_broadcast
            .is_some_and(|t| now < t + BROADCAST_EXPECTED_FOR);
        let turn = self
            .turn
            .and_then(|(id, _)| self.cfs.get(&id))
            .map(|cf| cf.config.target.address);
        self.tuned
            .filter(|t| {
                recent && t.ack && t.address != Address::BROADCAST && Some(t.address) == turn
            })
            .map(|t| t.address)
    }

    /// Build the exchange for `work` on `id`: hand the packet to the link (unless this is a
    /// resend or a poll) and take what the link says to transmit.
    fn emit(&mut self, now: Duration, id: CfId, work: Work) -> Option<Action> {
        let cf = self.cfs.get_mut(&id)?;
        if cf.resend.is_some() {
            return self.emit_link(now, id, work, None);
        }
        let packet: Option<Frame> = match work {
            Work::Handshake | Work::Poll | Work::Estop => None,
            Work::Position { .. } => {
                let p = cf.position?;
                cf.position_fresh = false;
                match encode_unicast_position(cf.config.position_format, &p) {
                    Some(f) => Some(f),
                    None => {
                        cf.stats.positions_dropped += 1;
                        return self.emit_link(now, id, Work::Poll, None);
                    }
                }
            }
            Work::Setpoint { .. } => {
                cf.setpoint_fresh = false;
                cf.setpoint.clone()
            }
            Work::Watchdog => {
                let f = match self.config.estop_packet {
                    EstopPacket::Localization => to_bytes(Message::Localization(
                        Localization::EmergencyStopWatchdog {},
                    )),
                    _ => to_bytes(Message::Supervisor(Supervisor::EmergencyStopWatchdog {})),
                };
                // Mark it sent now, so a lost ack (resent by the link) does not queue another.
                cf.watchdog_last_sent = Some(now);
                f
            }
            Work::Request(rid) => {
                let idx = cf.requests.iter().position(|r| r.id == rid)?;
                let mut req = cf.requests.remove(idx)?;
                req.attempts = req.attempts.saturating_add(1);
                req.sent = req.sent.saturating_add(1);
                let f = req.packet.clone();
                cf.awaiting.push(AwaitingReply {
                    req,
                    deadline: None,
                    acked_at: None,
                    drained: false,
                });
                Some(f)
            }
            Work::SendOnly => {
                if cf.sendable_request().is_some() {
                    cf.send_only_streak = cf.send_only_streak.saturating_add(1);
                }
                let hold = if self.config.inline_mode {
                    self.config.pack_hold
                } else {
                    Duration::ZERO
                };
                let expired = cf.lone_head
                    && !hold.is_zero()
                    && cf.lone_since.is_some_and(|t| now >= t + hold);
                let frame = pop_send_only(&mut cf.send_only).map(|(frame, merged)| {
                    if merged {
                        cf.stats.send_only_merged += 1;
                    } else if packed_states(&frame).is_some_and(|(_, items)| !items.is_full()) {
                        cf.stats.send_only_lone += 1;
                        if expired {
                            cf.stats.send_only_hold_expired += 1;
                        }
                    }
                    frame
                });
                cf.queue_changed();
                frame
            }
        };
        if let Work::Request(_) = work {
            cf.send_only_streak = 0;
        }
        if let Work::Setpoint { .. } = work {
            cf.setpoint_last_sent = Some(now);
        }
        self.emit_link(now, id, work, packet)
    }

    fn emit_link(
        &mut self,
        _now: Duration,
        id: CfId,
        work: Work,
        packet: Option<Frame>,
    ) -> Option<Action> {
        let cf = self.cfs.get_mut(&id)?;
        if let Some(p) = &packet {
            if cf.link.send(p).is_err() {
                // Busy cannot happen (one exchange at a time, resends first); a closed link
                // drops the packet with the link.
                tracing::debug!(cf = id.0, "link refused a packet");
            }
        }
        let tx = cf.link.poll_transmit()?;
        let target = cf.config.target;
        self.in_flight = Some(InFlight::Unicast {
            cf: id,
            work,
            raw: false,
        });
        self.tune_unicast(target);
        Some(Action::Exchange {
            cf: id,
            target,
            bytes: tx.bytes,
        })
    }

    fn next_wakeup(&self, now: Duration) -> Duration {
        let mut until = now + MAX_IDLE;
        let mut at = |t: Duration| {
            // Something due in the past but not eligible yet is covered by `not_before`.
            if t > now && t < until {
                until = t;
            }
        };
        let poll = &self.config.poll;
        let hold = self.pack_hold();
        let deferring = self.switch_deferral(now).is_some();
        if deferring {
            if let Some(t) = self.last_position_broadcast {
                at(t + BROADCAST_EXPECTED_FOR);
            }
        }
        for cf in self.cfs.values() {
            if cf.link.state().is_terminal() {
                at(cf.link_down_at.unwrap_or(now) + self.config.reconnect_after);
                continue;
            }
            at(cf.not_before);
            if cf.position_fresh {
                at(cf.position_arrived + self.config.coalesce_window);
            }
            if let Some((due, _)) = cf.setpoint_due() {
                at(due);
            }
            if let Some(due) = cf.watchdog_due() {
                at(due);
            }
            at(cf.poll_due(now, poll));
            if let Some(t) = cf.lone_since.filter(|_| cf.lone_head && !hold.is_zero()) {
                at(t + hold);
            }
            if deferring {
                // Deferred class-5 work (see `switch_deferral`) goes when its deferral ends.
                if let Some(t) = cf.last_exchange {
                    at(t + self.config.defer_switch_max);
                }
            }
            for a in &cf.awaiting {
                if let Some(d) = a.deadline {
                    at(d);
                }
            }
            if let Some(t) = cf.link.poll_timeout() {
                at(Duration::from_micros(t.as_micros()));
            }
        }
        until
            .max(now + Duration::from_micros(1))
            .min(now + MAX_IDLE)
    }

    fn tune_unicast(&mut self, t: Target) {
        self.tune(Tuned {
            channel: t.channel,
            rate: t.rate,
            address: t.address,
            ack: true,
        });
    }

    fn tune_broadcast(&mut self, t: BroadcastTarget) {
        self.tune(Tuned {
            channel: t.channel,
            rate: t.rate,
            address: Address::BROADCAST,
            ack: false,
        });
    }

    /// Count the settings transfers this action implies, and what the naive loop would spend.
    fn tune(&mut self, new: Tuned) {
        let prev = self.tuned;
        let (ch, rate, addr, ack) = match prev {
            None => (1, 1, 1, 1),
            Some(p) => (
                u64::from(p.channel != new.channel),
                u64::from(p.rate != new.rate),
                u64::from(p.address != new.address),
                u64::from(p.ack != new.ack),
            ),
        };
        let actual = if self.config.inline_mode {
            0
        } else {
            ch + rate + addr + ack
        };
        // The thesis's loop sets channel and rate before every Crazyflie.
        let naive = 2 + addr + ack;
        self.stats.control_transfers += actual;
        self.stats.control_transfers_naive += naive;
        self.stats.control_transfers_saved = self
            .stats
            .control_transfers_naive
            .saturating_sub(self.stats.control_transfers);
        self.tuned = Some(new);
    }

    // -----------------------------------------------------------------------------------------
    // Results.

    /// Report the outcome of the last action.
    pub fn handle_result(&mut self, now: Duration, result: ActionResult) {
        let Some(flight) = self.in_flight.take() else {
            return;
        };
        match (flight, result) {
            (
                InFlight::Broadcast {
                    positions,
                    packets,
                    estop,
                },
                result,
            ) => {
                let ok = match result {
                    ActionResult::Broadcast(r) => r,
                    ActionResult::Exchange(r) => r.map(|_| ()),
                };
                match ok {
                    Ok(()) => {
                        self.stats.broadcasts += 1;
                        self.stats.broadcast_packets += u64::from(packets);
                        for (id, t) in positions {
                            self.stats.mocap_to_air.record(now.saturating_sub(t));
                            if let Some(cf) = self.cfs.get_mut(&id) {
                                cf.stats.positions_sent += 1;
                                cf.stats.positions_broadcast += 1;
                            }
                        }
                    }
                    Err(e) => {
                        self.stats.radio_errors += 1;
                        tracing::warn!(error = %e, "broadcast failed");
                        if matches!(e, RadioError::Unsupported { .. }) {
                            // Fall back to unicast for good; the positions go again that way.
                            self.config.broadcast = false;
                            self.planned.clear();
                            self.regroup();
                        }
                        // Only a refusal as unsupported re-arms the positions (they go by
                        // unicast now); any other error drops them, so that a radio failing
                        // at once can never make this a loop that spends no time.
                        let refused = matches!(e, RadioError::Unsupported { .. });
                        for (id, t) in positions {
                            if let Some(cf) = self.cfs.get_mut(&id) {
                                if refused && !estop && cf.position.is_some_and(|p| p.t_mocap == t)
                                {
                                    cf.position_fresh = true;
                                } else {
                                    cf.stats.positions_dropped += 1;
                                }
                            }
                        }
                    }
                }
            }
            (InFlight::Unicast { cf: id, work, raw }, result) => {
                let reply = match result {
                    ActionResult::Exchange(Ok(r)) => Some(r),
                    ActionResult::Exchange(Err(e)) | ActionResult::Broadcast(Err(e)) => {
                        self.stats.radio_errors += 1;
                        tracing::debug!(cf = id.0, error = %e, "exchange failed");
                        None
                    }
                    ActionResult::Broadcast(Ok(())) => None,
                };
                self.stats.exchanges += 1;
                if let (Some(r), Some(cf)) = (
                    reply
                        .as_ref()
                        .and_then(|r| r.rssi_dbm.filter(|_| r.acked())),
                    self.cfs.get_mut(&id),
                ) {
                    cf.stats.ack_rssi_dbm = Some(r);
                }
                let ack = reply.as_ref().map_or_else(Ack::lost, AckReply::to_link_ack);
                self.handle_ack(now, id, work, raw, &ack);
            }
        }
    }

    fn handle_ack(&mut self, now: Duration, id: CfId, work: Work, raw: bool, ack: &Ack) {
        let poll = self.config.poll;
        let backoff_after = self.config.backoff_after_failures;
        let max_backoff = self.config.max_backoff;
        let mut events = Vec::new();
        let mut done = Vec::new();
        let mut latency = None;
        {
            let Some(cf) = self.cfs.get_mut(&id) else {
                return;
            };
            cf.stats.exchanges += 1;
            cf.last_exchange = Some(now);
            if ack.acked {
                cf.stats.acks += 1;
                cf.consecutive_failures = 0;
                cf.not_before = Duration::ZERO;
            } else {
                cf.stats.not_acked += 1;
                cf.consecutive_failures = cf.consecutive_failures.saturating_add(1);
                if cf.consecutive_failures >= backoff_after {
                    let n = (cf.consecutive_failures - backoff_after).min(16);
                    let b = Duration::from_millis(1u64 << n).min(max_backoff);
                    cf.not_before = now + b;
                }
            }
            if raw {
                if ack.acked && work == Work::Estop {
                    cf.stats.estops_sent += 1;
                }
                return;
            }
            let handshaking = matches!(cf.link.state(), LinkState::Handshaking { .. });
            let downlink = cf.link.handle_ack(ts(now), ack);
            if ack.acked && !handshaking && downlink.is_none() {
                cf.stats.acks_empty += 1;
                if work == Work::Poll {
                    cf.stats.polls_empty += 1;
                }
            }
            if ack.acked && !handshaking {
                cf.resend = None;
                match work {
                    Work::Position { t_mocap } => {
                        cf.stats.positions_sent += 1;
                        cf.stats.positions_unicast += 1;
                        latency = Some(now.saturating_sub(t_mocap));
                    }
                    Work::Setpoint { keepalive } => {
                        cf.stats.setpoints_sent += 1;
                        if keepalive {
                            cf.stats.setpoint_keepalives += 1;
                        }
                    }
                    Work::Watchdog => cf.stats.watchdog_keepalives += 1,
                    Work::Estop => cf.stats.estops_sent += 1,
                    Work::Request(rid) => {
                        if let Some(a) = cf.awaiting.iter_mut().find(|a| a.req.id == rid) {
                            a.deadline = Some(now + a.req.options.timeout);
                            a.acked_at = Some(now);
                        }
                    }
                    Work::SendOnly => cf.stats.send_only_sent += 1,
                    Work::Poll | Work::Handshake => cf.stats.polls += 1,
                }
            } else if ack.acked {
                cf.stats.polls += 1;
            } else if cf.connected() && !handshaking {
                // Same bytes next time (Safelink); remember what they carry.
                cf.resend = Some(work);
            }
            cf.downlink_pending = ack.acked && downlink.is_some();
            if ack.acked && downlink.is_none() {
                for a in cf.awaiting.iter_mut().filter(|a| a.acked_at.is_some()) {
                    a.drained = true;
                }
            }
            if ack.acked {
                match &downlink {
                    Some(_) => cf.poll_interval = (cf.poll_interval / 2).max(poll.min_interval),
                    None => {
                        cf.poll_interval = (cf.poll_interval * 5 / 4)
                            .max(cf.poll_interval + Duration::from_micros(100))
                            .min(poll.idle_interval)
                    }
                }
            }
            if let Some(frame) = downlink {
                cf.stats.downlink_packets += 1;
                match Message::decode(Direction::Downlink, &frame) {
                    Ok(Message::Log(_)) | Ok(Message::Computation(_)) => {
                        cf.busy_until = now + BUSY_HOLD;
                    }
                    Ok(_) => {}
                    Err(e) => {
                        cf.stats.downlink_decode_errors += 1;
                        tracing::debug!(cf = id.0, error = %e, "undecodable downlink packet");
                    }
                }
                if let Some(i) = cf
                    .awaiting
                    .iter()
                    .position(|a| a.req.matcher.matches(&frame))
                {
                    let a = cf.awaiting.swap_remove(i);
                    cf.stats.requests_completed += 1;
                    done.push((id, a.req.id, Ok(frame)));
                } else {
                    for a in &mut cf.awaiting {
                        a.queue_moved(now);
                    }
                    events.push(Event::Downlink {
                        cf: id,
                        packet: frame,
                    });
                }
            }
            while let Some(ev) = cf.link.poll_event() {
                events.push(Event::Link { cf: id, event: ev });
            }
            if cf.link.state().is_terminal() {
                cf.link_down_at = Some(now);
                cf.resend = None;
                fail_all(cf, id, RequestError::LinkLost, &mut done);
            }
        }
        if let Some(l) = latency {
            self.stats.mocap_to_air.record(l);
        }
        for e in events {
            self.push_event(e);
        }
        for (cf, id, result) in done {
            self.push_event(Event::RequestDone { cf, id, result });
        }
    }
}

fn fail_all(
    cf: &mut CfState,
    id: CfId,
    err: RequestError,
    done: &mut Vec<(CfId, RequestId, Result<Frame, RequestError>)>,
) {
    for r in cf
        .requests
        .drain(..)
        .chain(cf.awaiting.drain(..).map(|a| a.req))
    {
        cf.stats.requests_failed += 1;
        done.push((id, r.id, Err(err.clone())));
    }
}

/// The packed computation states a send-only frame carries (port 11 channel 3 towards the
/// vehicle), if it is one.
fn packed_states(frame: &Frame) -> Option<(StateEncoding, ArrayVec<LocState, MAX_PACKED_STATES>)> {
    let (&h, payload) = frame.split_first()?;
    let header = crtp::Header::from_byte(h);
    if (header.port, header.channel) != (Port::COMPUTATION, Channel::C3) {
        return None;
    }
    match Computation::decode(Direction::Uplink, Channel::C3, payload) {
        Ok(Computation::LocalizationPacked { encoding, items }) => Some((encoding, items)),
        _ => None,
    }
}

/// Whether the queue's head is a packet of packed states with room for more (`None` if not),
/// and then the index of the first later packet whose states it would take along
/// ([`pop_send_only`]'s rule).
fn head_partner(queue: &VecDeque<Frame>) -> Option<Option<usize>> {
    let (encoding, items) = packed_states(queue.front()?)?;
    if items.is_full() {
        return None;
    }
    Some(queue.iter().enumerate().skip(1).find_map(|(i, f)| {
        let (e, more) = packed_states(f)?;
        let fits = items.len() + more.len() <= MAX_PACKED_STATES;
        let disjoint = more
            .iter()
            .all(|s| items.iter().all(|t| t.src_agent != s.src_agent));
        (e == encoding && fits && disjoint).then_some(i)
    }))
}

/// The next send-only frame, and whether it was merged (module docs, "Computation packing"):
/// a packed-states frame with room takes the states of the first later one in the queue with
/// the same encoding, room for them, and no source in common, which leaves the queue.
fn pop_send_only(queue: &mut VecDeque<Frame>) -> Option<(Frame, bool)> {
    let first = queue.pop_front()?;
    let Some((encoding, mut items)) = packed_states(&first) else {
        return Some((first, false));
    };
    if items.is_full() {
        return Some((first, false));
    }
    let partner = queue.iter().enumerate().find_map(|(i, f)| {
        let (e, more) = packed_states(f)?;
        let fits = items.len() + more.len() <= MAX_PACKED_STATES;
        let disjoint = more
            .iter()
            .all(|s| items.iter().all(|t| t.src_agent != s.src_agent));
        (e == encoding && fits && disjoint).then_some((i, more))
    });
    let Some((i, more)) = partner else {
        return Some((first, false));
    };
    items.extend(more);
    match pack_states(encoding, &items) {
        Ok(merged) => {
            queue.remove(i);
            Some((merged, true))
        }
        // Cannot happen (both decoded from this encoding, and they fit); send the first alone.
        Err(_) => Some((first, false)),
    }
}

fn checked_frame(packet: &[u8]) -> Result<Frame, CoreError> {
    if packet.is_empty() {
        return Err(CoreError::InvalidPacket("empty packet"));
    }
    if packet.len() > MAX_PACKET {
        return Err(CoreError::InvalidPacket("longer than 32 bytes"));
    }
    Ok(packet.iter().copied().collect())
}

fn encode_unicast_position(format: PositionFormat, p: &Position) -> Option<Frame> {
    let m = match format {
        PositionFormat::ThesisUnicast | PositionFormat::ThesisPacked => {
            Message::ThesisCommander(ThesisCommander::PositionData {
                x_m: p.x,
                y_m: p.y,
                z_m: p.z,
                yaw_rad: p.yaw,
            })
        }
        PositionFormat::StockPacked => Message::Localization(Localization::ExtPosition {
            x_m: p.x,
            y_m: p.y,
            z_m: p.z,
        }),
        PositionFormat::StockPosePacked => {
            let [qx, qy, qz, qw] = yaw_quat(p.yaw);
            Message::Localization(Localization::ExtPose {
                x_m: p.x,
                y_m: p.y,
                z_m: p.z,
                qx,
                qy,
                qz,
                qw,
            })
        }
    };
    if ![p.x, p.y, p.z, p.yaw].iter().all(|v| v.is_finite()) {
        return None;
    }
    to_bytes(m)
}

#[cfg(test)]
mod tests;
