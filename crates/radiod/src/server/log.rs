//! `radiod.v1.Log`: the log TOC, and subscriptions to log variables at a rate.
//!
//! # The budget
//! A Crazyflie has [`MAX_BLOCKS`] log blocks and [`MAX_VARIABLES`] block variables in all.
//! The blocks startup created (the config's `log` blocks, which feed telemetry, battery and
//! the recording) come first; what is left is shared by every SubscribeLog stream through
//! [`Budgets`]:
//! - a subscription reuses a running API block of the same period whose variables include
//!   all of its own (several clients asking for the same thing cost one block);
//! - otherwise it gets a new block of its own (id [`FIRST_API_BLOCK`] and up, clear of the
//!   startup blocks' ids), if one block and its variables are left on **every** targeted
//!   Crazyflie; else the call fails with RESOURCE_EXHAUSTED before anything is sent, and the
//!   message says what is left. Nothing is ever evicted.
//! - a block is deleted on the Crazyflie when its last subscriber's stream ends.
//!
//! Variables are not appended to a running block (a shared block would change its layout
//! under its other subscribers); a block holds what its first subscriber asked for.
//!
//! # Data path
//! The session publishes data of blocks it did not create as [`CfEvent::LogRaw`]; each
//! stream's task subscribes to its Crazyflies' events, decodes its blocks with the layout it
//! holds, and pushes samples into a drop-oldest [`stream`] buffer of [`LOG_CAPACITY`]. A
//! lagging task loses events (counted in `dropped`); the session never waits.
//!
//! # Reconnection
//! Startup begins with a log RESET, which deletes every block. A block remembers the startup
//! report it was created under; when a Crazyflie's report changes (a new startup finished),
//! its blocks are created again by the first stream task that notices, and samples resume.

use std::collections::{BTreeMap, BTreeSet};
use std::sync::{Arc, Mutex, PoisonError, Weak};
use std::time::{Duration, SystemTime};

use crtp::log::{Log as LogMsg, LogVariable, MAX_BLOCK_VARIABLES, MAX_DATA_BYTES};
use crtp::message::Service;
use crtp::value::LogType;
use radiod_api::v1 as pb;
use radiod_api::v1::log_server::Log;
use tokio::sync::broadcast::error::RecvError;
use tonic::{Request, Response, Status};

use super::convert::resolve;
use super::fleet::timestamp;
use super::params::{ready_session, request_status};
use super::stream::{self, DropOldest, DropOldestStream};
use super::Api;
use crate::federation::forward::forward_or_return;
use crate::fleet::{CfEvent, InitReport, SessionHandle};
use crate::scheduler::{ReplyMatcher, RequestOptions};

/// Log blocks per Crazyflie (the firmware's `LOG_MAX_BLOCKS`).
pub const MAX_BLOCKS: usize = 16;
/// Block variables per Crazyflie, over all blocks (the firmware's `LOG_MAX_OPS`).
pub const MAX_VARIABLES: usize = 128;
/// The first block id the API uses; startup numbers its blocks from 1.
pub const FIRST_API_BLOCK: u8 = 0x40;
/// Samples buffered per stream.
pub const LOG_CAPACITY: usize = 256;
/// Timeout and retries of each block command (as patient as a parameter request).
pub const LOG_REQUEST: RequestOptions = super::params::PARAM_REQUEST;
/// `EEXIST` from CREATE: the block is already there (a re-creation that raced another).
const EEXIST: u8 = 17;

/// The firmware's period for `rate_hz`: the nearest multiple of 10 ms, at least 10 ms.
pub fn period_ms(rate_hz: u32) -> u16 {
    let ideal = 1000.0 / f64::from(rate_hz.max(1));
    let steps = (ideal / 10.0).round().max(1.0);
    // At most 100 steps (1 Hz), so the cast cannot truncate.
    (steps as u16).saturating_mul(10)
}

pub fn type_to_pb(t: LogType) -> pb::LogType {
    match t {
        LogType::U8 => pb::LogType::Uint8,
        LogType::U16 => pb::LogType::Uint16,
        LogType::U32 => pb::LogType::Uint32,
        LogType::I8 => pb::LogType::Int8,
        LogType::I16 => pb::LogType::Int16,
        LogType::I32 => pb::LogType::Int32,
        LogType::F32 => pb::LogType::Float,
        LogType::Fp16 => pb::LogType::Fp16,
    }
}

/// Where an API block is.
#[derive(Debug, Clone)]
enum BlockState {
    /// Being created (first time or again) by one task.
    Creating,
    /// Running under this startup report (held weakly: the allocation, hence its address,
    /// stays while the block remembers it, so a later report can never compare equal).
    Running(Weak<InitReport>),
    /// Created under an older report (a RESET has deleted it): create it again.
    Stale,
}

/// One block the API created on one Crazyflie.
#[derive(Debug, Clone)]
pub struct ApiBlock {
    pub period_ms: u16,
    pub variables: Vec<(String, u16, LogType)>,
    subscribers: u32,
    state: BlockState,
}

/// One Crazyflie's API blocks.
#[derive(Debug, Default)]
struct CfBlocks {
    blocks: BTreeMap<u8, ApiBlock>,
}

/// What is left of one Crazyflie's budget.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Left {
    pub blocks: usize,
    pub variables: usize,
}

/// Every Crazyflie's API blocks. Cheap to clone.
#[derive(Debug, Clone, Default)]
pub struct Budgets {
    inner: Arc<Mutex<BTreeMap<String, CfBlocks>>>,
}

impl BlockState {
    /// Running under `r` (a report is replaced, never changed, by each startup).
    fn running_under(&self, r: &Arc<InitReport>) -> bool {
        matches!(self, BlockState::Running(w) if std::ptr::eq(w.as_ptr(), Arc::as_ptr(r)))
    }
}

/// What one subscription holds on one Crazyflie.
#[derive(Debug, Clone)]
pub struct Share {
    pub cf: String,
    pub block_id: u8,
    /// The block needs creating by the holder of this share.
    pub create: bool,
}

impl Budgets {
    fn lock(&self) -> std::sync::MutexGuard<'_, BTreeMap<String, CfBlocks>> {
        self.inner.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// What is left on `cf` given the startup report.
    fn left(cf: &CfBlocks, report: &InitReport) -> Left {
        let startup_vars: usize = report.blocks.iter().map(|b| b.variables.len()).sum();
        let api_vars: usize = cf.blocks.values().map(|b| b.variables.len()).sum();
        Left {
            blocks: MAX_BLOCKS.saturating_sub(report.blocks.len() + cf.blocks.len()),
            variables: MAX_VARIABLES.saturating_sub(startup_vars + api_vars),
        }
    }

    /// What is left on `cf` now.
    pub fn left_on(&self, cf: &str, report: &InitReport) -> Left {
        let all = self.lock();
        match all.get(cf) {
            Some(c) => Self::left(c, report),
            None => Self::left(&CfBlocks::default(), report),
        }
    }

    /// Take a share on every Crazyflie of `wants`, or none (RESOURCE_EXHAUSTED, with what is
    /// left). `wants`: (name, report, variables with TOC id and type).
    #[allow(clippy::type_complexity)]
    pub fn reserve(
        &self,
        period_ms: u16,
        wants: &[(String, Arc<InitReport>, Vec<(String, u16, LogType)>)],
    ) -> Result<Vec<Share>, Status> {
        let mut all = self.lock();
        let mut plan = Vec::with_capacity(wants.len());
        for (name, report, vars) in wants {
            let cf = all.entry(name.clone()).or_default();
            let shared = cf.blocks.iter().find(|(_, b)| {
                b.period_ms == period_ms
                    && b.state.running_under(report)
                    && vars
                        .iter()
                        .all(|(n, _, _)| b.variables.iter().any(|(m, _, _)| m == n))
            });
            if let Some((&id, _)) = shared {
                plan.push((name.clone(), id, false));
                continue;
            }
            let left = Self::left(cf, report);
            if left.blocks < 1 || left.variables < vars.len() {
                return Err(Status::resource_exhausted(format!(
                    "{name}: the log budget is used up: {} of {MAX_BLOCKS} blocks and {} of \
                     {MAX_VARIABLES} variables are left (a block carries at most \
                     {MAX_DATA_BYTES} bytes of variables); this subscription needs 1 block \
                     and {} variables",
                    left.blocks,
                    left.variables,
                    vars.len()
                )));
            }
            let id = (FIRST_API_BLOCK..=u8::MAX)
                .find(|id| {
                    !cf.blocks.contains_key(id) && !report.blocks.iter().any(|b| b.block_id == *id)
                })
                .ok_or_else(|| Status::resource_exhausted(format!("{name}: no free block id")))?;
            plan.push((name.clone(), id, true));
        }
        // Every Crazyflie has room: commit.
        let mut shares = Vec::with_capacity(plan.len());
        for ((name, id, create), (_, _, vars)) in plan.into_iter().zip(wants) {
            let cf = all.entry(name.clone()).or_default();
            if create {
                cf.blocks.insert(
                    id,
                    ApiBlock {
                        period_ms,
                        variables: vars.clone(),
                        subscribers: 1,
                        state: BlockState::Creating,
                    },
                );
            } else if let Some(b) = cf.blocks.get_mut(&id) {
                b.subscribers += 1;
            }
            shares.push(Share {
                cf: name,
                block_id: id,
                create,
            });
        }
        Ok(shares)
    }

    /// The layout of a block.
    pub fn layout(&self, cf: &str, block_id: u8) -> Option<ApiBlock> {
        self.lock().get(cf)?.blocks.get(&block_id).cloned()
    }

    /// The block was created under `report` (`None`: creation failed; it stays to be retried).
    fn created(&self, cf: &str, block_id: u8, report: Option<&Arc<InitReport>>) {
        if let Some(b) = self
            .lock()
            .get_mut(cf)
            .and_then(|c| c.blocks.get_mut(&block_id))
        {
            b.state = match report {
                Some(r) => BlockState::Running(Arc::downgrade(r)),
                None => BlockState::Stale,
            };
        }
    }

    /// If `cf`'s block is from before `report`, claim its re-creation.
    fn claim_stale(&self, cf: &str, block_id: u8, report: &Arc<InitReport>) -> Option<ApiBlock> {
        let mut all = self.lock();
        let b = all.get_mut(cf)?.blocks.get_mut(&block_id)?;
        match b.state {
            BlockState::Creating => None,
            ref st if st.running_under(report) => None,
            _ => {
                b.state = BlockState::Creating;
                Some(b.clone())
            }
        }
    }

    /// Give back a share; `true` when it was the block's last one (the caller deletes it on
    /// the Crazyflie).
    pub fn release(&self, share: &Share) -> bool {
        let mut all = self.lock();
        let Some(cf) = all.get_mut(&share.cf) else {
            return false;
        };
        let last = match cf.blocks.get_mut(&share.block_id) {
            Some(b) => {
                b.subscribers = b.subscribers.saturating_sub(1);
                b.subscribers == 0
            }
            None => false,
        };
        if last {
            cf.blocks.remove(&share.block_id);
        }
        last
    }
}

#[derive(Debug, Clone)]
pub struct LogService {
    api: Api,
    budgets: Budgets,
}

impl LogService {
    pub fn new(api: Api) -> LogService {
        LogService {
            api,
            budgets: Budgets::default(),
        }
    }
}

fn packet(m: &LogMsg) -> Result<Vec<u8>, Status> {
    m.to_raw()
        .map(|r| r.to_bytes().to_vec())
        .map_err(|e| Status::internal(format!("encoding a log packet: {e}")))
}

/// One block command; the reply's `[cmd, block, result]` must say 0 (or EEXIST for a create).
async fn control(h: &SessionHandle, m: &LogMsg, create: bool) -> Result<(), Status> {
    let pkt = packet(m)?;
    let matcher = ReplyMatcher::echo_prefix(&pkt, 2)
        .ok_or_else(|| Status::internal("empty log control packet"))?;
    let reply = h
        .scheduler()
        .request(h.id(), &pkt, matcher, LOG_REQUEST)
        .await
        .map_err(|e| request_status(h.name(), "log block", e))?;
    match reply.get(1..) {
        Some([_, _, 0]) => Ok(()),
        Some([_, _, EEXIST]) if create => Ok(()),
        Some([_, _, s]) => Err(Status::internal(format!(
            "{}: the firmware refused a log block command with errno {s}",
            h.name()
        ))),
        _ => Err(Status::internal(format!(
            "{}: unexpected log control reply {:02x?}",
            h.name(),
            reply.to_vec()
        ))),
    }
}

/// CREATE (+ APPEND past 9 variables) and START_V2.
async fn create_block(h: &SessionHandle, block_id: u8, b: &ApiBlock) -> Result<(), Status> {
    let vars: Vec<LogVariable> = b
        .variables
        .iter()
        .map(|(_, id, t)| LogVariable::toc(*id, *t))
        .collect();
    for (i, chunk) in vars.chunks(MAX_BLOCK_VARIABLES).enumerate() {
        let variables = chunk.iter().copied().collect();
        let m = if i == 0 {
            LogMsg::CreateBlockV2 {
                block_id,
                variables,
                trailing: Default::default(),
            }
        } else {
            LogMsg::AppendBlockV2 {
                block_id,
                variables,
                trailing: Default::default(),
            }
        };
        control(h, &m, i == 0).await?;
    }
    control(
        h,
        &LogMsg::StartBlockV2 {
            block_id,
            period_ms: b.period_ms,
        },
        false,
    )
    .await
}

/// Best effort: a block that cannot be deleted now goes with the next RESET.
async fn delete_block(h: &SessionHandle, block_id: u8) {
    if let Err(e) = control(h, &LogMsg::DeleteBlock { block_id }, false).await {
        tracing::debug!(cf = %h.name(), block_id, %e, "log block not deleted");
    }
}

fn stamp(m: &mut pb::SubscribeLogResponse, d: u64) {
    m.dropped = d;
}

/// One Crazyflie of a subscription, as its stream task holds it.
struct Member {
    handle: SessionHandle,
    share: Share,
    /// The block's variables, in packet order.
    layout: Vec<(String, LogType)>,
    events: tokio::sync::broadcast::Receiver<CfEvent>,
    report: Option<Arc<InitReport>>,
}

#[tonic::async_trait]
impl Log for LogService {
    async fn get_log_toc(
        &self,
        request: Request<pb::GetLogTocRequest>,
    ) -> Result<Response<pb::GetLogTocResponse>, Status> {
        forward_or_return!(self.api, request, cf, GetLogToc);
        let (_, report) = ready_session(&self.api, &request.get_ref().cf)?;
        let toc = &report.log_toc;
        Ok(Response::new(pb::GetLogTocResponse {
            variables: toc
                .iter()
                .map(|e| pb::LogVariable {
                    name: format!("{}.{}", e.group.as_str(), e.name.as_str()),
                    id: u32::from(e.id),
                    r#type: type_to_pb(e.ty) as i32,
                })
                .collect(),
            crc: toc.info.crc,
        }))
    }

    type SubscribeLogStream = DropOldestStream<pb::SubscribeLogResponse>;

    async fn subscribe_log(
        &self,
        request: Request<pb::SubscribeLogRequest>,
    ) -> Result<Response<Self::SubscribeLogStream>, Status> {
        // Counted first: a full server starts nothing (docs/api.md, "Limits").
        let permit = self.api.streams.acquire(request.remote_addr())?;
        let r = request.into_inner();
        if r.variables.is_empty() {
            return Err(Status::invalid_argument("variables: name at least one"));
        }
        let unique: BTreeSet<&String> = r.variables.iter().collect();
        if unique.len() != r.variables.len() {
            return Err(Status::invalid_argument(
                "variables: each variable at most once",
            ));
        }
        if !(1..=100).contains(&r.rate_hz) {
            return Err(Status::invalid_argument(format!(
                "rate_hz: 1 to 100, got {}",
                r.rate_hz
            )));
        }
        let names = resolve(&self.api, r.target.as_ref(), false)?;
        let period = period_ms(r.rate_hz);
        let rate_hz = 1000.0 / f64::from(period);
        let mut wants = Vec::with_capacity(names.len());
        let mut handles = BTreeMap::new();
        for n in &names {
            let (h, report) = ready_session(&self.api, n)?;
            let mut vars = Vec::with_capacity(r.variables.len());
            for v in &r.variables {
                let e = report.log_toc.find(v).ok_or_else(|| {
                    Status::invalid_argument(format!("{n} has no log variable {v:?}"))
                })?;
                vars.push((v.clone(), e.id, e.ty));
            }
            let bytes: usize = vars.iter().map(|(_, _, t)| t.size()).sum();
            if bytes > MAX_DATA_BYTES {
                return Err(Status::invalid_argument(format!(
                    "variables: {bytes} bytes; one subscription carries at most \
                     {MAX_DATA_BYTES} bytes (one block)"
                )));
            }
            handles.insert(n.clone(), h);
            wants.push((n.clone(), report, vars));
        }
        let shares = self.budgets.reserve(period, &wants)?;
        // Subscribe before creating the blocks, so the first samples are not missed.
        let mut members = Vec::with_capacity(shares.len());
        for (share, (_, report, _)) in shares.into_iter().zip(&wants) {
            let Some(h) = handles.get(&share.cf).cloned() else {
                continue;
            };
            let layout = self
                .budgets
                .layout(&share.cf, share.block_id)
                .map(|b| b.variables.into_iter().map(|(n, _, t)| (n, t)).collect())
                .unwrap_or_default();
            members.push(Member {
                events: h.subscribe(),
                handle: h,
                share,
                layout,
                report: Some(Arc::clone(report)),
            });
        }
        for i in 0..members.len() {
            let Some(m) = members.get(i) else { continue };
            if !m.share.create {
                continue;
            }
            let Some(b) = self.budgets.layout(&m.share.cf, m.share.block_id) else {
                continue;
            };
            if let Err(e) = create_block(&m.handle, m.share.block_id, &b).await {
                // All or nothing: give back every share (deleting what was created).
                for m in &members {
                    if self.budgets.release(&m.share) {
                        delete_block(&m.handle, m.share.block_id).await;
                    }
                }
                return Err(e);
            }
            self.budgets
                .created(&m.share.cf, m.share.block_id, m.report.as_ref());
        }
        let (tx, rx) = stream::channel(LOG_CAPACITY, stamp);
        let wanted: Arc<[String]> = r.variables.into();
        // The stream ends when every member's task has ended (each holds a producer).
        for m in members {
            tokio::spawn(run_member(
                self.api.clone(),
                self.budgets.clone(),
                m,
                Arc::clone(&wanted),
                rate_hz,
                tx.clone(),
            ));
        }
        Ok(Response::new(rx.holding(permit)))
    }
}

/// The values `wanted` out of one data packet of `layout`.
pub fn decode(
    layout: &[(String, LogType)],
    wanted: &[String],
    data: &[u8],
) -> Option<std::collections::HashMap<String, f64>> {
    let types: Vec<LogType> = layout.iter().map(|(_, t)| *t).collect();
    let values = crtp::value::decode_log_values(&types, data).ok()?;
    Some(
        layout
            .iter()
            .zip(values.iter())
            .filter(|((n, _), _)| wanted.contains(n))
            .map(|((n, _), v)| (n.clone(), v.to_f64()))
            .collect(),
    )
}

/// One Crazyflie of one stream: decode its block's data into the stream until the client
/// goes, then give the share back (deleting the block if it was the last).
async fn run_member(
    api: Api,
    budgets: Budgets,
    mut m: Member,
    wanted: Arc<[String]>,
    rate_hz: f64,
    tx: DropOldest<pb::SubscribeLogResponse>,
) {
    let shutdown = api.daemon.shutdown_token().clone();
    // Re-creation after a reconnect is checked at this pace.
    let mut check = tokio::time::interval(Duration::from_millis(200));
    check.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let delete = loop {
        tokio::select! {
            () = shutdown.cancelled() => {
                tx.fail(Status::unavailable("radiod is shutting down"));
                break false;
            }
            () = tx.cancelled() => break true,
            _ = check.tick() => recreate_if_needed(&budgets, &mut m).await,
            e = m.events.recv() => match e {
                Ok(CfEvent::LogRaw { block_id, timestamp_ms, data, .. })
                    if block_id == m.share.block_id =>
                {
                    let Some(values) = decode(&m.layout, &wanted, &data) else { continue };
                    let sent = tx.send(pb::SubscribeLogResponse {
                        cf: m.share.cf.clone(),
                        firmware_time_ms: timestamp_ms,
                        receive_time: Some(timestamp(SystemTime::now())),
                        values,
                        rate_hz,
                        dropped: 0,
                    });
                    if !sent {
                        break true;
                    }
                }
                Ok(_) => {}
                // Counted as this stream's losses (events of other blocks included: the
                // bus does not say whose were lost).
                Err(RecvError::Lagged(n)) => tx.count_dropped(n),
                // The session is gone (removed): so is its block.
                Err(RecvError::Closed) => break false,
            },
        }
    };
    if budgets.release(&m.share) && delete {
        delete_block(&m.handle, m.share.block_id).await;
    }
}

/// After a new startup (which RESET every block), create this member's block again.
async fn recreate_if_needed(budgets: &Budgets, m: &mut Member) {
    let Some(report) = m.handle.init_report() else {
        return;
    };
    if m.report.as_ref().is_some_and(|r| Arc::ptr_eq(r, &report)) {
        // Still the report it was created under, unless creation failed and is retried.
        if !matches!(
            budgets
                .layout(&m.share.cf, m.share.block_id)
                .map(|b| b.state),
            Some(BlockState::Stale)
        ) {
            return;
        }
    }
    if !matches!(
        m.handle.state(),
        crate::fleet::SessionState::Ready
            | crate::fleet::SessionState::TakingOff
            | crate::fleet::SessionState::Flying
            | crate::fleet::SessionState::Landing
            | crate::fleet::SessionState::Landed
            | crate::fleet::SessionState::Emergency
    ) {
        return;
    }
    m.report = Some(Arc::clone(&report));
    let Some(b) = budgets.claim_stale(&m.share.cf, m.share.block_id, &report) else {
        return;
    };
    match create_block(&m.handle, m.share.block_id, &b).await {
        Ok(()) => budgets.created(&m.share.cf, m.share.block_id, Some(&report)),
        Err(e) => {
            tracing::warn!(cf = %m.share.cf, block = m.share.block_id, %e, "log block not re-created; retrying");
            budgets.created(&m.share.cf, m.share.block_id, None);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fleet::startup::BlockLayout;
    use crtp::toc::{Toc, TocInfo};

    fn report(startup_blocks: usize) -> Arc<InitReport> {
        Arc::new(InitReport {
            protocol_version: 4,
            log_toc: Toc::new(TocInfo { count: 0, crc: 0 }),
            param_toc: Toc::new(TocInfo { count: 0, crc: 0 }),
            log_toc_cached: false,
            param_toc_cached: false,
            blocks: (1..=startup_blocks)
                .map(|i| BlockLayout {
                    block_id: u8::try_from(i).unwrap(),
                    name: format!("b{i}"),
                    variables: vec![("pm.vbat".into(), LogType::F32)],
                })
                .collect(),
            firmware: None,
            firmware_clock: None,
        })
    }

    fn vars(n: usize) -> Vec<(String, u16, LogType)> {
        (0..n)
            .map(|i| (format!("g.v{i}"), u16::try_from(i).unwrap(), LogType::U8))
            .collect()
    }

    #[test]
    fn periods_are_whole_tens_of_ms() {
        assert_eq!(period_ms(100), 10);
        assert_eq!(period_ms(50), 20);
        assert_eq!(period_ms(33), 30);
        assert_eq!(period_ms(1), 1000);
        assert_eq!(period_ms(7), 140);
    }

    #[test]
    fn the_budget_is_shared_and_refused_cleanly() {
        let b = Budgets::default();
        let r = report(2);
        let want = |n| vec![("cf1".to_owned(), Arc::clone(&r), vars(n))];
        // Fourteen blocks are left after startup's two.
        let mut shares = Vec::new();
        for p in 1..=14u16 {
            let s = b.reserve(p * 10, &want(3)).unwrap();
            assert!(s[0].create);
            b.created("cf1", s[0].block_id, Some(&r));
            shares.push(s);
        }
        assert_eq!(
            b.left_on("cf1", &r),
            Left {
                blocks: 0,
                variables: 128 - 2 - 42
            }
        );
        let e = b.reserve(500, &want(1)).unwrap_err();
        assert_eq!(e.code(), tonic::Code::ResourceExhausted);
        assert!(e.message().contains("0 of 16 blocks"), "{}", e.message());
        // The same variables at the same rate share a running block.
        let again = b.reserve(10, &want(2)).unwrap();
        assert!(!again[0].create);
        assert_eq!(again[0].block_id, shares[0][0].block_id);
        assert!(!b.release(&again[0]));
        assert!(b.release(&shares[0][0]));
        assert_eq!(b.left_on("cf1", &r).blocks, 1);
    }

    #[test]
    fn all_or_nothing_over_crazyflies() {
        let b = Budgets::default();
        let full = report(16);
        let free = report(0);
        let e = b
            .reserve(
                10,
                &[
                    ("cf1".to_owned(), Arc::clone(&free), vars(1)),
                    ("cf2".to_owned(), Arc::clone(&full), vars(1)),
                ],
            )
            .unwrap_err();
        assert_eq!(e.code(), tonic::Code::ResourceExhausted);
        assert!(e.message().starts_with("cf2"));
        assert_eq!(b.left_on("cf1", &free).blocks, 16);
        // Too many variables is refused too.
        let e = b
            .reserve(10, &[("cf1".to_owned(), free, vars(129))])
            .unwrap_err();
        assert_eq!(e.code(), tonic::Code::ResourceExhausted);
    }

    #[test]
    fn decode_picks_the_wanted_variables() {
        let layout = vec![
            ("a".to_owned(), LogType::U8),
            ("b".to_owned(), LogType::I16),
        ];
        let v = decode(&layout, &["b".to_owned()], &[7, 0xFE, 0xFF]).unwrap();
        assert_eq!(v.len(), 1);
        assert_eq!(v.get("b"), Some(&-2.0));
        assert!(decode(&layout, &["b".to_owned()], &[7]).is_none());
    }
}
