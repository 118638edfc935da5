//! The scheduler's tokio task and the handle the rest of radiod uses.
//!
//! ```text
//!  SchedulerHandle ──set_position / set_setpoint / send_only──▶ Inbox (latest-wins slots,
//!        │                                                     bounded FIFO), then Notify
//!        ├──emergency_stop──▶ estop flag (checked first, every cycle)
//!        └──add/remove/request/stats──▶ bounded mpsc ──▶ task: run(radio, core, ...)
//!                                                           │ poll_action → Radio → handle_result
//!  DownlinkReceiver ◀── per-CF drop-oldest ring ◀──────────┘ events
//! ```
//!
//! # Backpressure, flow by flow
//! - **Positions, setpoints**: latest-wins slots in the inbox; `set_*` never blocks (a mutex
//!   held for a copy) and a value overwritten before the task took it counts as superseded.
//! - **Send-only**: a bounded FIFO per CF in the inbox ([`SchedulerConfig::inbox_capacity`])
//!   and another in the core ([`super::CfConfig::send_only_capacity`]); both drop the oldest
//!   packet when full and count it. `send_only` never blocks.
//! - **Link restart** ([`SchedulerHandle::restart_link`]): a flag in the inbox, taken on the
//!   next cycle; asking twice before then is one restart. Never blocks.
//! - **Emergency stop**: no queue. A flag and a short list of targets (collapsed to "all" if it
//!   would grow past [`ESTOP_LIST_CAPACITY`]), read before anything else every cycle, and a
//!   wake-up for an idle task. The only wait is for the radio operation already on the air
//!   (the radio is half-duplex; one operation is a few milliseconds at most).
//! - **Commands** (add/remove CF, requests, stats): a bounded mpsc
//!   ([`SchedulerConfig::command_capacity`]); the caller **waits** when it is full. A request
//!   whose CF's request queue is full fails at once with [`RequestError::Busy`] (the caller
//!   decides whether to retry): the scheduler never holds a caller for the air's sake.
//! - **Downlink**: a ring per CF ([`SchedulerConfig::downlink_capacity`]); when the subscriber
//!   is slow the oldest packet is dropped and counted. The scheduler never waits on a consumer.
//! - **Stats**: a `watch`, overwritten every [`SchedulerConfig::stats_interval`], and at once
//!   after a link came up or went down (a session learns its link state from them: a restart
//!   waited up to a whole interval for it, chaos seed 221).
//!
//! Shutdown: cancel the token; the task stops between two radio operations (each a few ms at
//! most), fails pending requests with `Shutdown`, closes the downlink rings and publishes final
//! stats.
//!
//! # USB errors and unplugs
//! - A **transient** error (`RadioError::is_transient`: timeout, pipe/stall, overflow, I/O) is
//!   counted (`RadioSchedStats::usb_transient_errors`) and followed by a pause of 1 ms,
//!   doubling with each further error in a row up to 16 ms. A failed exchange is sent again
//!   with the same bytes (Safelink makes a repeat harmless; counted in `usb_retries`) unless an
//!   emergency stop is waiting, which goes first; a failed broadcast is not repeated (its
//!   positions are dropped, as the core documents), since the Crazyflies may have heard it.
//! - More than [`TRANSIENT_ERROR_LIMIT`] transient errors in a row (about 80 ms of pauses) are
//!   **persistent** and handled as an unplug, as is `RadioError::Disconnected`.
//! - **Unplugged**: one warning; `Core::radio_lost` makes every link `Lost` at once (the
//!   sessions see it in the next stats, published at once) and the task keeps serving its
//!   handle: commands, requests (which fail with `LinkLost`), estops (kept for later) and
//!   stats (`unplugged`, `unplugs`). Nothing else in the fleet is touched: each radio has its
//!   own task. Every [`SchedulerConfig::reopen_backoff_min`] (100 ms), doubling up to
//!   [`SchedulerConfig::reopen_backoff_max`] (by default also 100 ms), it tries
//!   `Radio::reopen` (the same dongle, by serial); attempts are counted (`reopen_attempts`)
//!   and failures logged at debug level only. It tries for as long as it runs.
//! - **Back**: one info line; `Core::radio_back` starts every link with a fresh Safelink
//!   handshake, and the sessions run their startup again as after any lost link.

use std::collections::{BTreeMap, VecDeque};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};
use std::time::Duration;

use crtp::safelink::Frame;
use tokio::sync::{mpsc, oneshot, watch, Notify};
use tokio_util::sync::CancellationToken;

use super::core::{
    ActionResult, CfConfig, CfId, Core, CoreConfig, CoreError, EstopTarget, Event, Position,
    ReplyMatcher, RequestError, RequestId, RequestOptions,
};
use super::stats::SchedulerStats;
use super::Action;
use crate::radio::{Radio, RadioError};

/// Estop targets waiting to be read by the task; past this many, the list becomes "all" (a
/// stop for more CFs than asked is the safe side).
pub const ESTOP_LIST_CAPACITY: usize = 64;

/// Transient USB errors in a row that are still retried; one more is persistent, and the
/// dongle is handled as unplugged (module docs).
pub const TRANSIENT_ERROR_LIMIT: u32 = 8;
/// The pause after the first transient error in a row; it doubles with each further one.
const TRANSIENT_PAUSE_MIN: Duration = Duration::from_millis(1);
const TRANSIENT_PAUSE_MAX: Duration = Duration::from_millis(16);

/// Task-level settings.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SchedulerConfig {
    /// `broadcast` and `inline_mode` are overridden from the radio's `RadioInfo` (broadcast is
    /// used only if both this and the dongle allow it).
    pub core: CoreConfig,
    pub command_capacity: usize,
    pub inbox_capacity: usize,
    pub downlink_capacity: usize,
    pub stats_interval: Duration,
    /// Commands handled per cycle at most, so a command flood cannot delay the air.
    pub max_commands_per_cycle: usize,
    /// After the dongle is lost, the first reopen is tried this long after; each failure
    /// doubles the wait…
    pub reopen_backoff_min: Duration,
    /// …up to this.
    pub reopen_backoff_max: Duration,
}

impl Default for SchedulerConfig {
    fn default() -> Self {
        SchedulerConfig {
            core: CoreConfig::default(),
            command_capacity: 256,
            inbox_capacity: 64,
            downlink_capacity: 64,
            stats_interval: Duration::from_millis(100),
            max_commands_per_cycle: 64,
            reopen_backoff_min: Duration::from_millis(100),
            // Not more: a vehicle lost in flight is recovered only after the reopen, and a
            // wait of up to 500 ms once the dongle was back used a third of a vanished
            // client's 1.5 s (chaos seed 221: back, then found 207 ms later). An attempt is
            // one bus listing on a short-lived thread.
            reopen_backoff_max: Duration::from_millis(100),
        }
    }
}

/// Why the task stopped.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SchedulerExit {
    Shutdown,
    /// Every handle was dropped: nobody can talk to the scheduler any more.
    HandlesDropped,
}

/// Errors from the handle.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum HandleError {
    #[error("no Crazyflie {0:?} on this scheduler")]
    UnknownCf(CfId),
    #[error("the scheduler has stopped")]
    Closed,
    #[error(transparent)]
    Core(#[from] CoreError),
}

#[derive(Debug, Default)]
enum SetpointSlot {
    #[default]
    Empty,
    Set(Frame),
    Clear,
}

#[derive(Debug, Default)]
struct Inbox {
    position: Option<Position>,
    setpoint: SetpointSlot,
    /// Bounded by `SchedulerConfig::inbox_capacity`, drop-oldest.
    send_only: VecDeque<Frame>,
    positions_superseded: u64,
    setpoints_superseded: u64,
    send_only_dropped: u64,
    /// [`SchedulerHandle::restart_link`] asked since the last cycle.
    restart_link: bool,
}

#[derive(Debug, Default)]
struct Estops {
    list: Vec<EstopTarget>,
}

#[derive(Debug)]
struct Shared {
    epoch: tokio::time::Instant,
    inbox: Mutex<BTreeMap<CfId, Inbox>>,
    inbox_capacity: usize,
    estop_pending: AtomicBool,
    estops: Mutex<Estops>,
    wake: Notify,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // A panic while holding one of these short locks leaves plain data behind; carry on.
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

impl Shared {
    fn now(&self) -> Duration {
        tokio::time::Instant::now().saturating_duration_since(self.epoch)
    }
}

#[derive(Debug)]
struct DownlinkRing {
    buf: VecDeque<Frame>,
    capacity: usize,
    dropped: u64,
    closed: bool,
}

#[derive(Debug)]
struct DownlinkQueue {
    ring: Mutex<DownlinkRing>,
    notify: Notify,
}

impl DownlinkQueue {
    fn new(capacity: usize) -> DownlinkQueue {
        DownlinkQueue {
            ring: Mutex::new(DownlinkRing {
                buf: VecDeque::new(),
                capacity: capacity.max(1),
                dropped: 0,
                closed: false,
            }),
            notify: Notify::new(),
        }
    }

    /// Never waits: when full, the oldest packet goes.
    fn push(&self, f: Frame) {
        let mut r = lock(&self.ring);
        if r.buf.len() >= r.capacity {
            r.buf.pop_front();
            r.dropped += 1;
        }
        r.buf.push_back(f);
        drop(r);
        self.notify.notify_one();
    }

    fn close(&self) {
        lock(&self.ring).closed = true;
        self.notify.notify_one();
    }

    fn dropped(&self) -> u64 {
        lock(&self.ring).dropped
    }
}

/// One CF's downlink packets not consumed by a request (log data, console, computation, …),
/// header first, link bits cleared. Bounded; a slow reader loses the oldest (counted).
#[derive(Debug)]
pub struct DownlinkReceiver {
    queue: Arc<DownlinkQueue>,
}

impl DownlinkReceiver {
    /// The next packet; `None` once the CF is removed or the scheduler stopped and the ring
    /// is empty.
    pub async fn recv(&mut self) -> Option<Frame> {
        loop {
            {
                let mut r = lock(&self.queue.ring);
                if let Some(f) = r.buf.pop_front() {
                    return Some(f);
                }
                if r.closed {
                    return None;
                }
            }
            self.queue.notify.notified().await;
        }
    }

    pub fn try_recv(&mut self) -> Option<Frame> {
        lock(&self.queue.ring).buf.pop_front()
    }

    /// Packets this receiver lost to drop-oldest.
    pub fn dropped(&self) -> u64 {
        self.queue.dropped()
    }
}

enum Command {
    AddCf {
        id: CfId,
        config: CfConfig,
        reply: oneshot::Sender<Result<DownlinkReceiver, CoreError>>,
    },
    RemoveCf {
        id: CfId,
        reply: oneshot::Sender<Result<(), CoreError>>,
    },
    Request {
        cf: CfId,
        packet: Frame,
        matcher: ReplyMatcher,
        options: RequestOptions,
        reply: oneshot::Sender<Result<Frame, RequestError>>,
    },
    Stats {
        reply: oneshot::Sender<SchedulerStats>,
    },
}

/// The rest of radiod's way into one radio's scheduler. Cheap to clone.
#[derive(Debug, Clone)]
pub struct SchedulerHandle {
    commands: mpsc::Sender<Command>,
    shared: Arc<Shared>,
    stats: watch::Receiver<SchedulerStats>,
}

impl core::fmt::Debug for Command {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(match self {
            Command::AddCf { .. } => "AddCf",
            Command::RemoveCf { .. } => "RemoveCf",
            Command::Request { .. } => "Request",
            Command::Stats { .. } => "Stats",
        })
    }
}

impl SchedulerHandle {
    /// Whether two handles reach the same scheduler task.
    pub fn same_scheduler(&self, other: &SchedulerHandle) -> bool {
        Arc::ptr_eq(&self.shared, &other.shared)
    }

    /// The scheduler's clock: stamp `Position::t_mocap` with this (or convert to it).
    pub fn now(&self) -> Duration {
        self.shared.now()
    }

    /// Add a CF; its downlink comes out of the returned receiver.
    pub async fn add_cf(
        &self,
        id: CfId,
        config: CfConfig,
    ) -> Result<DownlinkReceiver, HandleError> {
        let (reply, rx) = oneshot::channel();
        lock(&self.shared.inbox).entry(id).or_default();
        self.commands
            .send(Command::AddCf { id, config, reply })
            .await
            .map_err(|_| HandleError::Closed)?;
        match rx.await.map_err(|_| HandleError::Closed)? {
            Ok(r) => Ok(r),
            Err(e) => {
                if !matches!(e, CoreError::Duplicate(_)) {
                    lock(&self.shared.inbox).remove(&id);
                }
                Err(e.into())
            }
        }
    }

    pub async fn remove_cf(&self, id: CfId) -> Result<(), HandleError> {
        lock(&self.shared.inbox).remove(&id);
        let (reply, rx) = oneshot::channel();
        self.commands
            .send(Command::RemoveCf { id, reply })
            .await
            .map_err(|_| HandleError::Closed)?;
        Ok(rx.await.map_err(|_| HandleError::Closed)??)
    }

    fn with_inbox<T>(&self, id: CfId, f: impl FnOnce(&mut Inbox) -> T) -> Result<T, HandleError> {
        let r = {
            let mut map = lock(&self.shared.inbox);
            let inbox = map.get_mut(&id).ok_or(HandleError::UnknownCf(id))?;
            f(inbox)
        };
        self.shared.wake.notify_one();
        Ok(r)
    }

    /// Latest wins; never blocks.
    pub fn set_position(&self, id: CfId, p: Position) -> Result<(), HandleError> {
        self.with_inbox(id, |i| {
            if i.position.replace(p).is_some() {
                i.positions_superseded += 1;
            }
        })
    }

    /// A whole mocap frame at once, so the task sees every CF's fresh position together and
    /// packs them without waiting for the coalescing window. Unknown CFs are skipped.
    pub fn set_positions(&self, positions: &[(CfId, Position)]) {
        {
            let mut map = lock(&self.shared.inbox);
            for (id, p) in positions {
                if let Some(i) = map.get_mut(id) {
                    if i.position.replace(*p).is_some() {
                        i.positions_superseded += 1;
                    }
                }
            }
        }
        self.shared.wake.notify_one();
    }

    /// Latest wins; never blocks. `packet` is the encoded setpoint (header first).
    pub fn set_setpoint(&self, id: CfId, packet: &[u8]) -> Result<(), HandleError> {
        let frame = frame(packet)?;
        self.with_inbox(id, |i| {
            if matches!(i.setpoint, SetpointSlot::Set(_)) {
                i.setpoints_superseded += 1;
            }
            i.setpoint = SetpointSlot::Set(frame);
        })
    }

    /// Stop streaming (and keeping alive) setpoints for this CF.
    pub fn clear_setpoint(&self, id: CfId) -> Result<(), HandleError> {
        self.with_inbox(id, |i| i.setpoint = SetpointSlot::Clear)
    }

    /// Start this CF's link afresh ([`Core::restart_link`](super::Core::restart_link)): for a
    /// session that has stopped hearing its Crazyflie although the link still reads up (a
    /// Crazyflie that rebooted has reset its Safelink bits and its log blocks). Never blocks.
    pub fn restart_link(&self, id: CfId) -> Result<(), HandleError> {
        self.with_inbox(id, |i| i.restart_link = true)
    }

    /// Send once, no reply expected. Never blocks; drop-oldest (counted) when full.
    pub fn send_only(&self, id: CfId, packet: &[u8]) -> Result<(), HandleError> {
        let frame = frame(packet)?;
        let cap = self.shared.inbox_capacity.max(1);
        self.with_inbox(id, |i| {
            if i.send_only.len() >= cap {
                i.send_only.pop_front();
                i.send_only_dropped += 1;
            }
            i.send_only.push_back(frame);
        })
    }

    /// Send `packet` reliably and wait for the reply `matcher` recognises, retrying on
    /// timeout. Waits while the command queue is full; fails with `Busy` at once when the CF's
    /// request queue is.
    pub async fn request(
        &self,
        cf: CfId,
        packet: &[u8],
        matcher: ReplyMatcher,
        options: RequestOptions,
    ) -> Result<Frame, RequestError> {
        let packet =
            frame(packet).map_err(|_| RequestError::Invalid("empty or longer than 32 bytes"))?;
        let (reply, rx) = oneshot::channel();
        self.commands
            .send(Command::Request {
                cf,
                packet,
                matcher,
                options,
                reply,
            })
            .await
            .map_err(|_| RequestError::Shutdown)?;
        rx.await.map_err(|_| RequestError::Shutdown)?
    }

    /// Emergency stop, at top priority: bypasses every queue. Never blocks.
    pub fn emergency_stop(&self, target: EstopTarget) {
        {
            let mut e = lock(&self.shared.estops);
            if e.list.len() >= ESTOP_LIST_CAPACITY {
                e.list.clear();
                e.list.push(EstopTarget::All);
            } else {
                e.list.push(target);
            }
        }
        self.shared.estop_pending.store(true, Ordering::Release);
        self.shared.wake.notify_one();
    }

    /// The latest published statistics.
    pub fn stats(&self) -> watch::Receiver<SchedulerStats> {
        self.stats.clone()
    }

    /// A fresh snapshot from the task.
    pub async fn stats_now(&self) -> Result<SchedulerStats, HandleError> {
        let (reply, rx) = oneshot::channel();
        self.commands
            .send(Command::Stats { reply })
            .await
            .map_err(|_| HandleError::Closed)?;
        rx.await.map_err(|_| HandleError::Closed)
    }
}

fn frame(packet: &[u8]) -> Result<Frame, HandleError> {
    if packet.is_empty() || packet.len() > crtp::MAX_PACKET {
        return Err(HandleError::Core(CoreError::InvalidPacket(
            "empty or longer than 32 bytes",
        )));
    }
    Ok(packet.iter().copied().collect())
}

/// Start the scheduler for `radio` on the current tokio runtime. The task stops when
/// `shutdown` is cancelled, when every handle is dropped, or when the radio is gone.
pub fn spawn<R: Radio + 'static>(
    radio: R,
    config: SchedulerConfig,
    shutdown: CancellationToken,
) -> (SchedulerHandle, tokio::task::JoinHandle<SchedulerExit>) {
    let mut core_config = config.core;
    let info = radio.info();
    core_config.broadcast &= info.capabilities.broadcast;
    core_config.inline_mode = info.inline_mode != crtp::usb::InlineMode::Off;
    let shared = Arc::new(Shared {
        epoch: tokio::time::Instant::now(),
        inbox: Mutex::new(BTreeMap::new()),
        inbox_capacity: config.inbox_capacity,
        estop_pending: AtomicBool::new(false),
        estops: Mutex::new(Estops::default()),
        wake: Notify::new(),
    });
    let (tx, rx) = mpsc::channel(config.command_capacity.max(1));
    let (stats_tx, stats_rx) = watch::channel(SchedulerStats::default());
    let task = Task {
        core: Core::new(core_config),
        shared: shared.clone(),
        commands: rx,
        stats: stats_tx,
        downlinks: BTreeMap::new(),
        requests: BTreeMap::new(),
        config,
        inbox_counters: BTreeMap::new(),
        dongle: None,
        usb: UsbWatch::default(),
        link_changed: false,
    };
    let join = tokio::spawn(task.run(radio, shutdown));
    (
        SchedulerHandle {
            commands: tx,
            shared,
            stats: stats_rx,
        },
        join,
    )
}

#[derive(Debug, Default, Clone, Copy)]
struct InboxCounters {
    positions_superseded: u64,
    setpoints_superseded: u64,
    send_only_dropped: u64,
}

struct Task {
    core: Core,
    shared: Arc<Shared>,
    commands: mpsc::Receiver<Command>,
    stats: watch::Sender<SchedulerStats>,
    downlinks: BTreeMap<CfId, Arc<DownlinkQueue>>,
    /// Bounded by the CFs' request queues plus one in flight per port.
    requests: BTreeMap<RequestId, oneshot::Sender<Result<Frame, RequestError>>>,
    config: SchedulerConfig,
    inbox_counters: BTreeMap<CfId, InboxCounters>,
    dongle: Option<crate::radio::RadioStats>,
    usb: UsbWatch,
    /// A link came up or went down since the last publication: the stats go out at once.
    link_changed: bool,
}

/// The task's view of the dongle's health (module docs, "USB errors and unplugs").
#[derive(Debug, Default)]
struct UsbWatch {
    /// Transient errors since the last operation that did not fail with one.
    in_a_row: u32,
    transient_errors: u64,
    retries: u64,
    reopen_attempts: u64,
    down: Option<Down>,
}

#[derive(Debug, Clone, Copy)]
struct Down {
    since: Duration,
    next_try: Duration,
    backoff: Duration,
}

/// What one radio operation's result says about the dongle.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Usb {
    /// Done, or failed for a reason that is not the USB link's (a refused setting, say).
    Fine,
    /// A transient error, within the limit.
    Transient,
    /// Unplugged, or transient errors past the limit.
    Gone,
}

impl UsbWatch {
    fn judge<T>(&mut self, r: &Result<T, RadioError>) -> Usb {
        match r {
            Err(e) if e.is_fatal() => Usb::Gone,
            Err(e) if e.is_transient() => {
                self.transient_errors += 1;
                self.in_a_row = self.in_a_row.saturating_add(1);
                if self.in_a_row > TRANSIENT_ERROR_LIMIT {
                    Usb::Gone
                } else {
                    Usb::Transient
                }
            }
            _ => {
                self.in_a_row = 0;
                Usb::Fine
            }
        }
    }

    /// The pause after the latest transient error.
    fn pause(&self) -> Duration {
        let n = self.in_a_row.saturating_sub(1).min(8);
        (TRANSIENT_PAUSE_MIN * (1u32 << n)).min(TRANSIENT_PAUSE_MAX)
    }
}

impl Task {
    async fn run<R: Radio>(mut self, mut radio: R, shutdown: CancellationToken) -> SchedulerExit {
        let mut next_stats = Duration::ZERO;
        let exit = loop {
            if shutdown.is_cancelled() {
                break SchedulerExit::Shutdown;
            }
            let now = self.shared.now();
            self.take_estops();
            for _ in 0..self.config.max_commands_per_cycle {
                match self.commands.try_recv() {
                    Ok(c) => self.command(now, c),
                    Err(mpsc::error::TryRecvError::Empty) => break,
                    Err(mpsc::error::TryRecvError::Disconnected) => {
                        self.dispatch();
                        return self.finish(SchedulerExit::HandlesDropped);
                    }
                }
            }
            self.drain_inbox(now);
            // An estop that arrived while commands were handled still goes first.
            self.take_estops();
            if let Some(down) = self.usb.down {
                if now >= down.next_try {
                    self.try_reopen(&mut radio, now, down).await;
                } else {
                    let deadline = self.shared.epoch + down.next_try.min(next_stats);
                    if !self.wait(&shutdown, deadline).await {
                        return self.finish(SchedulerExit::HandlesDropped);
                    }
                }
                self.dispatch();
                let now = self.shared.now();
                if now >= next_stats {
                    self.publish(now);
                    next_stats = now + self.config.stats_interval;
                } else if self.link_changed {
                    self.publish(now);
                }
                continue;
            }
            let action = self.core.poll_action(now);
            let gone = match action {
                Action::Exchange { target, bytes, .. } => {
                    let (r, usb) = self.exchange(&mut radio, target, &bytes).await;
                    self.core
                        .handle_result(self.shared.now(), ActionResult::Exchange(r.clone()));
                    (usb == Usb::Gone).then(|| r.err()).flatten()
                }
                Action::Broadcast { target, bytes } => {
                    let r = radio.broadcast(target, &bytes).await;
                    let usb = self.after_one(&r).await;
                    self.core
                        .handle_result(self.shared.now(), ActionResult::Broadcast(r.clone()));
                    (usb == Usb::Gone).then(|| r.err()).flatten()
                }
                Action::BroadcastPair { target, a, b } => {
                    let r = radio.broadcast_pair(target, &a, &b).await;
                    let usb = self.after_one(&r).await;
                    self.core
                        .handle_result(self.shared.now(), ActionResult::Broadcast(r.clone()));
                    (usb == Usb::Gone).then(|| r.err()).flatten()
                }
                Action::Idle { until } => {
                    // Idle no longer than the next publication: a link the core has just
                    // declared lost (in the step that returned this) is published on time,
                    // not after a reconnect pause.
                    let deadline = self.shared.epoch + until.min(next_stats);
                    if !self.wait(&shutdown, deadline).await {
                        return self.finish(SchedulerExit::HandlesDropped);
                    }
                    None
                }
            };
            self.dispatch();
            let now = self.shared.now();
            if let Some(e) = gone {
                self.lose_radio(now, &e);
                self.publish(now);
                next_stats = now + self.config.stats_interval;
                continue;
            }
            if now >= next_stats {
                self.dongle = radio.stats().await.ok().or(self.dongle);
                self.publish(now);
                next_stats = now + self.config.stats_interval;
            } else if self.link_changed {
                self.publish(now);
            }
        };
        self.finish(exit)
    }

    /// Waits until `deadline`, a wake-up, shutdown or a command (handled here). False when
    /// every handle is gone (after dispatching what is left).
    async fn wait(&mut self, shutdown: &CancellationToken, deadline: tokio::time::Instant) -> bool {
        tokio::select! {
            biased;
            _ = shutdown.cancelled() => {}
            _ = self.shared.wake.notified() => {}
            c = self.commands.recv() => match c {
                Some(c) => self.command(self.shared.now(), c),
                None => {
                    self.dispatch();
                    return false;
                }
            },
            _ = tokio::time::sleep_until(deadline) => {}
        }
        true
    }

    /// One exchange, sent again after each transient error while within the limit and no
    /// emergency stop waits (module docs).
    async fn exchange<R: Radio>(
        &mut self,
        radio: &mut R,
        target: crate::radio::Target,
        bytes: &[u8],
    ) -> (Result<crate::radio::AckReply, RadioError>, Usb) {
        loop {
            let r = radio.exchange(target, bytes).await;
            let usb = self.after_one(&r).await;
            if usb != Usb::Transient || self.shared.estop_pending.load(Ordering::Acquire) {
                return (r, usb);
            }
            self.usb.retries += 1;
        }
    }

    /// Judge one operation's result, and pause after a transient error.
    async fn after_one<T>(&mut self, r: &Result<T, RadioError>) -> Usb {
        let usb = self.usb.judge(r);
        if usb == Usb::Transient {
            tokio::time::sleep(self.usb.pause()).await;
        }
        usb
    }

    fn lose_radio(&mut self, now: Duration, e: &RadioError) {
        let backoff = self.config.reopen_backoff_min;
        tracing::warn!(
            error = %e,
            cfs = self.core.cf_ids().count(),
            retry_ms_min = backoff.as_millis() as u64,
            retry_ms_max = self.config.reopen_backoff_max.as_millis() as u64,
            "radio unplugged: every link on it is lost; looking for the same dongle"
        );
        self.core.radio_lost(now);
        self.usb.in_a_row = 0;
        self.usb.down = Some(Down {
            since: now,
            next_try: now + backoff,
            backoff,
        });
    }

    async fn try_reopen<R: Radio>(&mut self, radio: &mut R, now: Duration, down: Down) {
        self.usb.reopen_attempts += 1;
        match radio.reopen().await {
            Ok(()) => {
                let back = self.shared.now();
                tracing::info!(
                    after_ms = back.saturating_sub(down.since).as_millis() as u64,
                    serial = radio.info().serial.as_deref().unwrap_or("?"),
                    "radio back: dongle reopened and configured; links start afresh"
                );
                self.core.radio_back(back);
                self.usb.down = None;
                self.usb.in_a_row = 0;
                self.dongle = radio.stats().await.ok().or(self.dongle);
            }
            Err(e) => {
                tracing::debug!(error = %e, "dongle not back yet");
                let backoff = (down.backoff * 2).min(self.config.reopen_backoff_max);
                self.usb.down = Some(Down {
                    next_try: self.shared.now().max(now) + backoff,
                    backoff,
                    ..down
                });
            }
        }
    }

    fn finish(mut self, exit: SchedulerExit) -> SchedulerExit {
        let now = self.shared.now();
        self.publish(now);
        for (_, tx) in std::mem::take(&mut self.requests) {
            let _ = tx.send(Err(RequestError::Shutdown));
        }
        for q in self.downlinks.values() {
            q.close();
        }
        exit
    }

    fn take_estops(&mut self) {
        if !self.shared.estop_pending.swap(false, Ordering::AcqRel) {
            return;
        }
        let list = std::mem::take(&mut lock(&self.shared.estops).list);
        for t in list {
            self.core.emergency_stop(t);
        }
    }

    fn command(&mut self, now: Duration, c: Command) {
        match c {
            Command::AddCf { id, config, reply } => {
                let r = self.core.add_cf(now, id, config).map(|()| {
                    let q = Arc::new(DownlinkQueue::new(self.config.downlink_capacity));
                    self.downlinks.insert(id, q.clone());
                    DownlinkReceiver { queue: q }
                });
                let _ = reply.send(r);
            }
            Command::RemoveCf { id, reply } => {
                let r = self.core.remove_cf(id);
                if let Some(q) = self.downlinks.remove(&id) {
                    q.close();
                }
                self.inbox_counters.remove(&id);
                let _ = reply.send(r);
            }
            Command::Request {
                cf,
                packet,
                matcher,
                options,
                reply,
            } => {
                let id = self.core.request(cf, &packet, matcher, options);
                self.requests.insert(id, reply);
            }
            Command::Stats { reply } => {
                // Dongle counters as of the last publication (at most `stats_interval` old).
                let _ = reply.send(self.snapshot(now));
            }
        }
    }

    fn drain_inbox(&mut self, now: Duration) {
        let mut map = lock(&self.shared.inbox);
        for (&id, inbox) in map.iter_mut() {
            let c = self.inbox_counters.entry(id).or_default();
            c.positions_superseded += std::mem::take(&mut inbox.positions_superseded);
            c.setpoints_superseded += std::mem::take(&mut inbox.setpoints_superseded);
            c.send_only_dropped += std::mem::take(&mut inbox.send_only_dropped);
            if std::mem::take(&mut inbox.restart_link) {
                // First, so that a setpoint from before the restart does not outlive it.
                let _ = self.core.restart_link(now, id);
            }
            // An entry may exist before the core knows the CF (add in flight): its values wait
            // in the inbox, except those the core refuses as unknown, which are dropped.
            if let Some(p) = inbox.position.take() {
                let _ = self.core.set_position(now, id, p);
            }
            match std::mem::take(&mut inbox.setpoint) {
                SetpointSlot::Empty => {}
                SetpointSlot::Set(f) => {
                    let _ = self.core.set_setpoint(now, id, &f);
                }
                SetpointSlot::Clear => {
                    let _ = self.core.clear_setpoint(id);
                }
            }
            for f in inbox.send_only.drain(..) {
                let _ = self.core.send_only(id, &f);
            }
        }
    }

    fn dispatch(&mut self) {
        while let Some(e) = self.core.poll_event() {
            match e {
                Event::Downlink { cf, packet } => {
                    if let Some(q) = self.downlinks.get(&cf) {
                        q.push(packet);
                    }
                }
                Event::RequestDone { id, result, .. } => {
                    if let Some(tx) = self.requests.remove(&id) {
                        // The caller may have given up; nothing to do then.
                        let _ = tx.send(result);
                    }
                }
                Event::Link { cf, event } => {
                    tracing::info!(cf = cf.0, ?event, "link event");
                    self.link_changed = true;
                }
            }
        }
    }

    fn snapshot(&self, now: Duration) -> SchedulerStats {
        let mut s = self.core.stats(now);
        s.dongle = self.dongle;
        s.radio.usb_transient_errors = self.usb.transient_errors;
        s.radio.usb_retries = self.usb.retries;
        s.radio.reopen_attempts = self.usb.reopen_attempts;
        for (id, cf) in s.cfs.iter_mut() {
            if let Some(q) = self.downlinks.get(id) {
                cf.downlink_dropped = q.dropped();
            }
            if let Some(c) = self.inbox_counters.get(id) {
                cf.positions_superseded += c.positions_superseded;
                cf.setpoints_superseded += c.setpoints_superseded;
                cf.send_only_dropped += c.send_only_dropped;
            }
        }
        s
    }

    fn publish(&mut self, now: Duration) {
        self.link_changed = false;
        let s = self.snapshot(now);
        self.stats.send_replace(s);
    }
}

#[cfg(test)]
mod tests;
