//! The startup sequence of one Crazyflie (thesis 4.1.2; reference §12):
//!
//! 1. platform protocol version (port 13 ch 1), refused below [`MIN_PROTOCOL_VERSION`];
//! 2. log RESET (blocks outlive a lost link), sent together with step 1 (a log reset means
//!    the same to every protocol version);
//! 3. log TOC and param TOC: info first, then the items unless the [`TocCache`] has the CRC;
//! 4. the firmware's own state: the [`HEALTH_BLOCK`] log block (`rfw.mode` and the watchdog
//!    counters on the thesis firmware, `supervisor.info` on stock), created and started, and
//!    its first sample awaited; a vehicle that is airborne ([`FirmwareState::airborne`]) is
//!    reported so in [`InitReport::firmware`] and step 4 is skipped (nothing reconfigures the
//!    controller of a vehicle in the air). A TOC without those variables skips this step;
//! 5. thesis firmware on the ground: controller gains (port 10 ch 1), controller select
//!    (ch 0), thrust controller off (ch 2), then the computation's parameters, rate and enable
//!    (port 11 ch 2);
//! 6. log blocks: CREATE (+ APPEND past 9 variables), START_BLOCK_V2.
//!
//! Every step is a scheduler request (reliable, with retries); the first failure ends the
//! sequence with a typed [`InitError`], and the session retries after its backoff. Progress
//! goes to a `watch` (latest wins; nobody is ever blocked by a slow reader).

use std::collections::BTreeMap;

use crtp::header::Direction;
use crtp::log::{Log, LogVariable, MAX_BLOCK_VARIABLES};
use crtp::message::{Message, Service};
use crtp::param::Param;
use crtp::platform::Platform;
use crtp::safelink::Frame;
use crtp::thesis::{Computation, Controller, ControllerType, PidIndex};
use crtp::toc::{Toc, TocEntry, TocInfo};
use crtp::value::{LogType, ParamType};
use tokio::sync::watch;

use super::core::FirmwareState;
use super::toc_cache::{CachedToc, TocCache};
use crate::config::{
    ComputationKind, ControllerConfig, ControllerKind, CrazyflieConfig, FirmwareKind,
    LocalizationParams, LogBlock, PidGains,
};
use crate::scheduler::{CfId, ReplyMatcher, RequestError, RequestOptions, SchedulerHandle};

/// The SGSF matrix `K = [K_s | K_i]` as the firmware takes it: 4 rows of 24, row-major.
pub type SgsfMatrix = [[f32; crtp::thesis::SGSF_COLS as usize]; crtp::thesis::SGSF_ROWS as usize];

/// TOC V2 (16-bit ids) needs protocol 4.
pub const MIN_PROTOCOL_VERSION: i32 = 4;
/// `EEXIST` from a log CREATE: the block is already there (cflib treats it as success).
const EEXIST: u8 = 17;

/// The log block startup adds after the config's: the firmware's own state, which the
/// session hands to its core (`fleet::core`'s `health`).
pub const HEALTH_BLOCK: &str = "radiod.health";
/// Its period: a cut or a fallback is known within this (plus the link's latency).
pub const HEALTH_PERIOD_MS: u16 = 100;
/// Waiting for its first sample: three periods per attempt, three attempts (each re-sends the
/// START, which the firmware accepts again).
const HEALTH_FIRST_SAMPLE: RequestOptions = RequestOptions {
    timeout: std::time::Duration::from_millis(300),
    retries: 2,
};
/// The thesis core's variables, in block order; `rfw.mode` is the one that must be there.
/// `pm.vbat` rides along (for both kinds) so that the battery guard sees a sag within a
/// health period, with or without a battery block in the config (chaos seeds 3, 13, 44: a
/// 500 ms battery block let a vehicle sink for up to half a second before radiod knew).
const THESIS_HEALTH: [&str; 5] = [
    "rfw.mode",
    "rfw.wdFallbacks",
    "rfw.wdCuts",
    "rfw.baseThrust",
    "pm.vbat",
];
/// The stock supervisor's.
const STOCK_HEALTH: [&str; 2] = ["supervisor.info", "pm.vbat"];

/// Where startup is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum InitStage {
    #[default]
    ProtocolVersion,
    LogReset,
    LogToc {
        done: u16,
        total: u16,
    },
    ParamToc {
        done: u16,
        total: u16,
    },
    Controller,
    Computation,
    LogBlocks,
    Done,
}

/// Why startup failed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum InitError {
    #[error("{step}: {source}")]
    Request {
        step: &'static str,
        source: RequestError,
    },
    #[error("{step}: unexpected reply {reply:02x?}")]
    BadReply { step: &'static str, reply: Vec<u8> },
    #[error("{step}: the firmware answered status {status}")]
    Status { step: &'static str, status: u8 },
    #[error("protocol version {0} is too old (need {MIN_PROTOCOL_VERSION})")]
    ProtocolTooOld(i32),
    #[error("{step}: {reason}")]
    Config { step: &'static str, reason: String },
}

/// A log block as created: its id and the types of its variables (to decode data).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BlockLayout {
    pub block_id: u8,
    pub name: String,
    pub variables: Vec<(String, LogType)>,
}

/// What startup learnt.
#[derive(Debug, Clone, PartialEq)]
pub struct InitReport {
    pub protocol_version: i32,
    pub log_toc: Toc<LogType>,
    pub param_toc: Toc<ParamType>,
    pub log_toc_cached: bool,
    pub param_toc_cached: bool,
    pub blocks: Vec<BlockLayout>,
    /// The firmware's state when startup read it (step 4); `None` when its TOC has no such
    /// variables.
    pub firmware: Option<FirmwareState>,
    /// That sample's arrival on the scheduler's clock and its log timestamp (the firmware's
    /// milliseconds since boot): with the last report before, it tells a reboot
    /// (`fleet::core::firmware_restarted`).
    pub firmware_clock: Option<(std::time::Duration, u32)>,
}

/// Everything the sequence needs.
#[derive(Debug, Clone)]
pub struct Startup {
    pub scheduler: SchedulerHandle,
    pub id: CfId,
    pub crazyflie: CrazyflieConfig,
    pub cache: Option<TocCache>,
    pub options: RequestOptions,
    pub progress: watch::Sender<InitStage>,
}

fn bytes<S: Service>(m: &S, step: &'static str) -> Result<Frame, InitError> {
    m.to_raw()
        .map(|r| r.to_bytes().iter().copied().collect())
        .map_err(|e| InitError::Config {
            step,
            reason: e.to_string(),
        })
}

fn payload(f: &Frame) -> &[u8] {
    f.get(1..).unwrap_or(&[])
}

impl Startup {
    /// Send `packet` and wait for the reply whose payload starts with the request's first `n`
    /// payload bytes.
    pub async fn request(
        &self,
        step: &'static str,
        packet: &[u8],
        n: usize,
    ) -> Result<Frame, InitError> {
        let matcher = ReplyMatcher::echo_prefix(packet, n).ok_or(InitError::Config {
            step,
            reason: "empty packet".into(),
        })?;
        self.scheduler
            .request(self.id, packet, matcher, self.options)
            .await
            .map_err(|source| InitError::Request { step, source })
    }

    /// A port 10/11 configure request: the reply's last byte is the errno status.
    async fn configure<S: Service>(
        &self,
        step: &'static str,
        m: &S,
        n: usize,
    ) -> Result<(), InitError> {
        let f = self.request(step, &bytes(m, step)?, n).await?;
        match payload(&f).last() {
            Some(0) => Ok(()),
            Some(&status) => Err(InitError::Status { step, status }),
            None => Err(InitError::BadReply {
                step,
                reply: f.to_vec(),
            }),
        }
    }

    pub async fn run(&self) -> Result<InitReport, InitError> {
        self.progress.send_replace(InitStage::ProtocolVersion);
        // Blocks from before a lost link are still running; the reply carries no status
        // worth checking (the firmware always succeeds). The two go out together (their ports
        // differ): after a lost link both replies wait behind the packets queued on board,
        // and one after the other the second waited again behind those queued meanwhile
        // (chaos seed 221: 61 ms of a 1.5 s bound).
        let reset = bytes(&Log::Reset {}, "log reset")?;
        let (version, reset) = tokio::join!(
            self.protocol_version(),
            self.request("log reset", &reset, 1)
        );
        let protocol_version = version?;
        if protocol_version < MIN_PROTOCOL_VERSION {
            return Err(InitError::ProtocolTooOld(protocol_version));
        }
        self.progress.send_replace(InitStage::LogReset);
        reset?;
        let (log_toc, log_toc_cached) = self.toc::<LogType>().await?;
        let (param_toc, param_toc_cached) = self.toc::<ParamType>().await?;
        self.progress.send_replace(InitStage::LogBlocks);
        let health_id =
            u8::try_from(self.crazyflie.log.len() + 1).map_err(|_| InitError::Config {
                step: "log blocks",
                reason: "too many log blocks".into(),
            })?;
        let health = self.health_block(health_id, &log_toc).await?;
        let firmware = health.as_ref().map(|(_, fw, _)| *fw);
        let firmware_clock = health.as_ref().map(|(_, _, clock)| *clock);
        let airborne = firmware.is_some_and(FirmwareState::airborne);
        if airborne {
            tracing::warn!(cf = %self.crazyflie.name, ?firmware,
                "airborne at connect: the controller is left as it is");
        }
        if self.crazyflie.firmware == FirmwareKind::Thesis && !airborne {
            self.progress.send_replace(InitStage::Controller);
            send_controller(self, &self.crazyflie.controller).await?;
            set_thrust_controller(self, false).await?;
            self.progress.send_replace(InitStage::Computation);
            self.computation().await?;
            if let Some((b, _, _)) = &health {
                if self.telemetry_in_state().await? {
                    // The states carry the health sample from now on: the block's own
                    // packets would cost the uplink a tenth of an exchange per 10 ms.
                    let stop = Log::StopBlock {
                        block_id: b.block_id,
                    };
                    self.log_control(&stop, false).await?;
                }
            }
        }
        self.progress.send_replace(InitStage::LogBlocks);
        let mut blocks = Vec::new();
        for (i, b) in self.crazyflie.log.iter().enumerate() {
            let block_id = u8::try_from(i + 1).map_err(|_| InitError::Config {
                step: "log blocks",
                reason: "too many log blocks".into(),
            })?;
            blocks.push(self.log_block(block_id, b, &log_toc).await?);
        }
        blocks.extend(health.map(|(b, _, _)| b));
        self.progress.send_replace(InitStage::Done);
        Ok(InitReport {
            protocol_version,
            log_toc,
            param_toc,
            log_toc_cached,
            param_toc_cached,
            blocks,
            firmware,
            firmware_clock,
        })
    }

    /// Step 4 (module docs): create and start the [`HEALTH_BLOCK`] and read its first sample:
    /// the firmware's state, and its arrival and log timestamp.
    async fn health_block(
        &self,
        block_id: u8,
        toc: &Toc<LogType>,
    ) -> Result<Option<(BlockLayout, FirmwareState, (std::time::Duration, u32))>, InitError> {
        let step = "firmware state";
        let names: &[&str] = match self.crazyflie.firmware {
            FirmwareKind::Thesis => &THESIS_HEALTH,
            FirmwareKind::Stock => &STOCK_HEALTH,
        };
        let found: Vec<(String, TocEntry<LogType>)> = names
            .iter()
            .filter_map(|n| toc.find(n).map(|e| ((*n).to_owned(), e.clone())))
            .collect();
        if found.first().map(|(n, _)| n.as_str()) != names.first().copied() {
            tracing::warn!(cf = %self.crazyflie.name, "the log TOC has no {}: the firmware's \
                watchdog state is not read, and an airborne vehicle is not recognised at connect",
                names.join("/"));
            return Ok(None);
        }
        let m = Log::CreateBlockV2 {
            block_id,
            variables: found
                .iter()
                .map(|(_, e)| LogVariable::toc(e.id, e.ty))
                .collect(),
            trailing: Default::default(),
        };
        self.log_control(&m, true).await?;
        let layout = BlockLayout {
            block_id,
            name: HEALTH_BLOCK.to_owned(),
            variables: found.iter().map(|(n, e)| (n.clone(), e.ty)).collect(),
        };
        // The START's reply is not what is awaited: the block's first data packet is.
        let start = bytes(
            &Log::StartBlockV2 {
                block_id,
                period_ms: HEALTH_PERIOD_MS,
            },
            step,
        )?;
        let matcher = crate::scheduler::ReplyMatcher::Custom {
            port: crtp::header::Port::LOG,
            channel: crtp::header::Channel::C2,
            matches: std::sync::Arc::new(move |p: &[u8]| p.first() == Some(&block_id)),
        };
        let f = self
            .scheduler
            .request(self.id, &start, matcher, HEALTH_FIRST_SAMPLE)
            .await
            .map_err(|source| InitError::Request { step, source })?;
        let at = self.scheduler.now();
        let blocks = BTreeMap::from([(block_id, layout.clone())]);
        let bad = || InitError::BadReply {
            step,
            reply: f.to_vec(),
        };
        let fw = decode_block(&blocks, &f)
            .and_then(|v| firmware_state(&v))
            .ok_or_else(bad)?;
        let Ok(Message::Log(Log::Data { timestamp_ms, .. })) =
            Message::decode(Direction::Downlink, &f)
        else {
            return Err(bad());
        };
        Ok(Some((layout, fw, (at, timestamp_ms))))
    }

    async fn protocol_version(&self) -> Result<i32, InitError> {
        let step = "protocol version";
        let f = self
            .request(step, &bytes(&Platform::ProtocolVersionQuery {}, step)?, 1)
            .await?;
        match Message::decode(Direction::Downlink, &f) {
            Ok(Message::Platform(Platform::ProtocolVersion {
                protocol_version, ..
            })) => Ok(protocol_version),
            _ => Err(InitError::BadReply {
                step,
                reply: f.to_vec(),
            }),
        }
    }

    async fn cached<T>(
        &self,
        info: TocInfo,
        read: fn(&TocCache, TocInfo) -> Option<Toc<T>>,
    ) -> Option<Toc<T>>
    where
        T: Send + 'static,
    {
        let cache = self.cache.clone()?;
        tokio::task::spawn_blocking(move || read(&cache, info))
            .await
            .ok()
            .flatten()
    }

    async fn store(&self, toc: CachedToc) {
        let Some(cache) = self.cache.clone() else {
            return;
        };
        // A cache that cannot be written only costs the next start its speed.
        match tokio::task::spawn_blocking(move || cache.store(&toc)).await {
            Ok(Ok(())) => {}
            Ok(Err(e)) => tracing::warn!(%e, "TOC cache write failed"),
            Err(e) => tracing::warn!(%e, "TOC cache task failed"),
        }
    }

    /// Fetches one TOC (log or param, as `T` says): its info, then the cached copy with that
    /// CRC, or else every item in turn, stored for the next start. `true` when cached.
    async fn toc<T: TocKind>(&self) -> Result<(Toc<T>, bool), InitError> {
        let step = T::STEP;
        let bad = |f: &Frame| InitError::BadReply {
            step,
            reply: f.to_vec(),
        };
        let f = self.request(step, &T::info_request()?, 1).await?;
        let info = Message::decode(Direction::Downlink, &f)
            .ok()
            .and_then(T::info)
            .ok_or_else(|| bad(&f))?;
        if let Some(t) = self.cached(info, T::read_cache).await {
            return Ok((t, true));
        }
        let mut toc = Toc::new(info);
        for id in 0..info.count {
            self.progress.send_replace(T::stage(id, info.count));
            let f = self.request(step, &T::item_request(id)?, 3).await?;
            let entry = Message::decode(Direction::Downlink, &f)
                .ok()
                .and_then(T::item)
                .ok_or_else(|| bad(&f))?;
            toc.insert(entry);
        }
        self.store(T::cache_entry(toc.clone())).await;
        Ok((toc, false))
    }

    async fn computation(&self) -> Result<(), InitError> {
        let c = &self.crazyflie.computation;
        if c.kind == ComputationKind::Localization {
            let params = c.localization.unwrap_or_default();
            let agent = self.crazyflie.agent.ok_or(InitError::Config {
                step: "computation",
                reason: "localization needs an agent number".into(),
            })?;
            send_localization_params(self, agent, params).await?;
        }
        if c.kind != ComputationKind::None {
            set_computation_rate(self, c.rate_hz).await?;
            if let Some(encoding) = c.state_encoding() {
                set_computation_encoding(self, encoding, None).await?;
            }
            // Written even when off: a vehicle that was not rebooted keeps what an earlier
            // session set, and the config's setting is what this session promises.
            if c.kind == ComputationKind::Localization {
                let bias = c.bias_setting().map_err(|e| InitError::Config {
                    step: "computation",
                    reason: e.to_string(),
                })?;
                set_bias_estimation(self, bias).await?;
            }
            set_computation_enabled(self, c.enabled).await?;
        }
        Ok(())
    }

    /// Port 11 opcode 5 (`docs/protocol.md`): with the localization on in a 16-bit encoding,
    /// the vehicle sends the [`HEALTH_BLOCK`]'s values as a telemetry record inside its
    /// states, every [`HEALTH_PERIOD_MS`]; with any other computation setting, off (written so
    /// that a vehicle keeps nothing an earlier session set). Whether the vehicle took it on:
    /// an older firmware answers `ENOEXEC`, and then its health block stays.
    async fn telemetry_in_state(&self) -> Result<bool, InitError> {
        let c = &self.crazyflie.computation;
        if c.kind != ComputationKind::Localization {
            return Ok(false);
        }
        self.set_telemetry(c.enabled && c.state_encoding().is_some_and(|e| e.is_compact()))
            .await
    }

    /// Port 11 opcode 5 on (`on`: every [`HEALTH_PERIOD_MS`]) or off; whether the vehicle
    /// sends the record now (an older firmware answers `ENOEXEC`: never).
    async fn set_telemetry(&self, on: bool) -> Result<bool, InitError> {
        let step = "telemetry in the state";
        let m = Computation::SetTelemetry {
            period_ms: if on { HEALTH_PERIOD_MS } else { 0 },
        };
        let f = self.request(step, &bytes(&m, step)?, 1).await?;
        match payload(&f).last() {
            Some(0) => Ok(on),
            Some(&status) => {
                tracing::debug!(cf = %self.crazyflie.name, status,
                    "the firmware has no telemetry record: the health block stays");
                Ok(false)
            }
            None => Err(InitError::BadReply {
                step,
                reply: f.to_vec(),
            }),
        }
    }

    async fn log_block(
        &self,
        block_id: u8,
        b: &LogBlock,
        toc: &Toc<LogType>,
    ) -> Result<BlockLayout, InitError> {
        let step = "log blocks";
        let mut vars = Vec::new();
        let mut layout = Vec::new();
        for name in &b.variables {
            let e = toc.find(name).ok_or_else(|| InitError::Config {
                step,
                reason: format!("{name} is not in the log TOC"),
            })?;
            vars.push(LogVariable::toc(e.id, e.ty));
            layout.push((name.clone(), e.ty));
        }
        for (i, chunk) in vars.chunks(MAX_BLOCK_VARIABLES).enumerate() {
            let variables = chunk.iter().copied().collect();
            let m = if i == 0 {
                Log::CreateBlockV2 {
                    block_id,
                    variables,
                    trailing: Default::default(),
                }
            } else {
                Log::AppendBlockV2 {
                    block_id,
                    variables,
                    trailing: Default::default(),
                }
            };
            self.log_control(&m, i == 0).await?;
        }
        self.log_control(
            &Log::StartBlockV2 {
                block_id,
                period_ms: b.period_ms,
            },
            false,
        )
        .await?;
        Ok(BlockLayout {
            block_id,
            name: b.name.clone(),
            variables: layout,
        })
    }

    async fn log_control(&self, m: &Log, create: bool) -> Result<(), InitError> {
        let step = "log blocks";
        let f = self.request(step, &bytes(m, step)?, 2).await?;
        match payload(&f) {
            [_, _, 0] => Ok(()),
            [_, _, EEXIST] if create => Ok(()),
            [_, _, status] => Err(InitError::Status {
                step,
                status: *status,
            }),
            _ => Err(InitError::BadReply {
                step,
                reply: f.to_vec(),
            }),
        }
    }
}

/// What differs between fetching the log TOC and the param TOC: the messages, the progress
/// stage and the cache entry. The procedure is [`Startup::toc`].
trait TocKind: Clone + Send + 'static {
    const STEP: &'static str;
    fn info_request() -> Result<Frame, InitError>;
    fn info(reply: Message) -> Option<TocInfo>;
    fn item_request(id: u16) -> Result<Frame, InitError>;
    fn item(reply: Message) -> Option<TocEntry<Self>>;
    fn stage(done: u16, total: u16) -> InitStage;
    fn read_cache(cache: &TocCache, info: TocInfo) -> Option<Toc<Self>>;
    fn cache_entry(toc: Toc<Self>) -> CachedToc;
}

impl TocKind for LogType {
    const STEP: &'static str = "log TOC";

    fn info_request() -> Result<Frame, InitError> {
        bytes(&Log::TocGetInfoV2 {}, Self::STEP)
    }

    fn info(reply: Message) -> Option<TocInfo> {
        match reply {
            Message::Log(Log::TocGetInfoV2Reply { count, crc, .. }) => Some(TocInfo { count, crc }),
            _ => None,
        }
    }

    fn item_request(id: u16) -> Result<Frame, InitError> {
        bytes(&Log::TocGetItemV2 { id }, Self::STEP)
    }

    fn item(reply: Message) -> Option<TocEntry<Self>> {
        match reply {
            Message::Log(Log::TocGetItemV2Reply {
                id,
                log_type,
                group,
                name,
            }) => Some(TocEntry {
                id,
                group,
                name,
                ty: log_type,
            }),
            _ => None,
        }
    }

    fn stage(done: u16, total: u16) -> InitStage {
        InitStage::LogToc { done, total }
    }

    fn read_cache(cache: &TocCache, info: TocInfo) -> Option<Toc<Self>> {
        cache.log(info)
    }

    fn cache_entry(toc: Toc<Self>) -> CachedToc {
        CachedToc::Log(toc)
    }
}

impl TocKind for ParamType {
    const STEP: &'static str = "param TOC";

    fn info_request() -> Result<Frame, InitError> {
        bytes(&Param::TocGetInfoV2 {}, Self::STEP)
    }

    fn info(reply: Message) -> Option<TocInfo> {
        match reply {
            Message::Param(Param::TocGetInfoV2Reply { count, crc }) => Some(TocInfo { count, crc }),
            _ => None,
        }
    }

    fn item_request(id: u16) -> Result<Frame, InitError> {
        bytes(&Param::TocGetItemV2 { id }, Self::STEP)
    }

    fn item(reply: Message) -> Option<TocEntry<Self>> {
        match reply {
            Message::Param(Param::TocGetItemV2Reply {
                id,
                param_type,
                group,
                name,
            }) => Some(TocEntry {
                id,
                group,
                name,
                ty: param_type,
            }),
            _ => None,
        }
    }

    fn stage(done: u16, total: u16) -> InitStage {
        InitStage::ParamToc { done, total }
    }

    fn read_cache(cache: &TocCache, info: TocInfo) -> Option<Toc<Self>> {
        cache.param(info)
    }

    fn cache_entry(toc: Toc<Self>) -> CachedToc {
        CachedToc::Param(toc)
    }
}

fn pid_message(index: PidIndex, g: PidGains) -> Controller {
    // Config validation keeps gains finite and within f32; the codec refuses anything else.
    Controller::PidGains {
        index,
        kp: g.kp as f32,
        ki: g.ki as f32,
        kd: g.kd as f32,
        i_limit: g.i_limit as f32,
    }
}

pub(crate) fn controller_type(kind: ControllerKind) -> ControllerType {
    match kind {
        ControllerKind::Pid => ControllerType::Pid,
        ControllerKind::Sgsf => ControllerType::Sgsf,
        ControllerKind::Bypass => ControllerType::Bypass,
    }
}

/// One PID loop's gains (port 10 ch 1).
pub(crate) async fn set_pid_gains(
    s: &Startup,
    index: PidIndex,
    g: PidGains,
) -> Result<(), InitError> {
    s.configure("PID gains", &pid_message(index, g), 2).await
}

/// Every gain the controller config names, then the select.
pub(crate) async fn send_controller(s: &Startup, c: &ControllerConfig) -> Result<(), InitError> {
    match c.kind {
        ControllerKind::Pid => {
            let t = c.pid_gains();
            for index in PidIndex::ALL {
                set_pid_gains(s, index, t.get(index)).await?;
            }
        }
        ControllerKind::Sgsf => {
            let k = c.sgsf_gains();
            // K = [K_s | K_i]: 4 rows of 24.
            for (row, (ks, ki)) in k.k_s.iter().zip(&k.k_i).enumerate() {
                let full: Vec<f32> = ks.iter().chain(ki).map(|v| *v as f32).collect();
                set_sgsf_row(s, row, &full).await?;
            }
        }
        ControllerKind::Bypass => {}
    }
    select_controller(s, c.kind).await
}

/// One row of the SGSF matrix, six values a packet (port 10 ch 1).
async fn set_sgsf_row(s: &Startup, row: usize, values: &[f32]) -> Result<(), InitError> {
    for (j, chunk) in values.chunks(crtp::thesis::SGSF_MAX_PER_PACKET).enumerate() {
        let m = Controller::SgsfGains {
            row: u8::try_from(row).unwrap_or(u8::MAX),
            col: u8::try_from(j * crtp::thesis::SGSF_MAX_PER_PACKET).unwrap_or(u8::MAX),
            k: chunk.iter().copied().collect(),
        };
        s.configure("SGSF gains", &m, 2).await?;
    }
    Ok(())
}

/// The whole SGSF matrix, row by row (16 packets).
pub(crate) async fn set_sgsf_gains(s: &Startup, k: &SgsfMatrix) -> Result<(), InitError> {
    for (row, values) in k.iter().enumerate() {
        set_sgsf_row(s, row, values).await?;
    }
    Ok(())
}

/// Port 10 ch 0 select (bumpless in the firmware).
pub(crate) async fn select_controller(s: &Startup, kind: ControllerKind) -> Result<(), InitError> {
    let m = Controller::Select {
        controller: controller_type(kind),
    };
    s.configure("controller select", &m, 1).await
}

/// Port 10 ch 2.
pub(crate) async fn set_thrust_controller(s: &Startup, enable: bool) -> Result<(), InitError> {
    s.configure(
        "thrust controller",
        &Controller::ThrustControl { enable },
        1,
    )
    .await
}

/// Port 11 ch 2 opcode 0.
pub(crate) async fn set_computation_enabled(s: &Startup, enable: bool) -> Result<(), InitError> {
    s.configure("computation enable", &Computation::Enable { enable }, 1)
        .await
}

/// Port 11 ch 2 opcode 3, for the localization (the only computation with a state encoding),
/// and with it what the startup chose for that encoding: with `health_block` (the
/// [`HEALTH_BLOCK`]'s id, when the startup made one) the telemetry record goes on for a
/// 16-bit encoding of an enabled localization and the block stops, or the record goes off
/// and the block starts again.
pub(crate) async fn set_computation_encoding(
    s: &Startup,
    encoding: crtp::thesis::StateEncoding,
    health_block: Option<u8>,
) -> Result<(), InitError> {
    let m = Computation::SetEncoding {
        computation: crtp::thesis::ComputationType::Localization,
        encoding,
    };
    s.configure("computation encoding", &m, 1).await?;
    let c = &s.crazyflie.computation;
    let Some(block_id) = health_block.filter(|_| c.kind == ComputationKind::Localization) else {
        return Ok(());
    };
    let riding = s.set_telemetry(c.enabled && encoding.is_compact()).await?;
    // Starting a block that runs already only restarts its period: no state to track here.
    let m = if riding {
        Log::StopBlock { block_id }
    } else {
        Log::StartBlockV2 {
            block_id,
            period_ms: HEALTH_PERIOD_MS,
        }
    };
    s.log_control(&m, false).await
}

/// Port 11 ch 2 opcode 4, for the localization (the only computation with a range bias).
pub(crate) async fn set_bias_estimation(
    s: &Startup,
    bias: crate::config::BiasSetting,
) -> Result<(), InitError> {
    s.configure("bias estimation", &bias.message(), 1).await
}

/// Port 11 ch 2 opcode 2.
pub(crate) async fn set_computation_rate(s: &Startup, rate_hz: u16) -> Result<(), InitError> {
    s.configure("computation rate", &Computation::SetRate { rate_hz }, 1)
        .await
}

/// Port 11 ch 2 opcode 1, localization.
pub(crate) async fn send_localization_params(
    s: &Startup,
    agent: u8,
    p: LocalizationParams,
) -> Result<(), InitError> {
    let m = Computation::UpdateLocalization {
        step_h: p.step_h as f32,
        k1: p.k1 as f32,
        k2: p.k2 as f32,
        k3: p.k3 as f32,
        agent,
        tdma_slot: p.tdma_slot.unwrap_or(agent),
    };
    s.configure("computation params", &m, 1).await
}

/// The firmware's state in a block's decoded values, if they carry it: `rfw.mode` (with the
/// watchdog counters when present) or `supervisor.info`.
pub fn firmware_state(values: &[(String, f64)]) -> Option<FirmwareState> {
    let get = |name: &str| values.iter().find(|(n, _)| n == name).map(|(_, v)| *v);
    // Log values are integers of their TOC type here; the casts cannot truncate.
    if let Some(mode) = get("rfw.mode") {
        return Some(FirmwareState::Thesis {
            mode: mode as u8,
            fallbacks: get("rfw.wdFallbacks").map(|v| v as u32),
            cuts: get("rfw.wdCuts").map(|v| v as u32),
            base_thrust: get("rfw.baseThrust").map(|v| v as u16),
        });
    }
    get("supervisor.info").map(|v| FirmwareState::Stock { info: v as u16 })
}

/// Decode one log data packet of a known block into `(name, value)` pairs.
pub fn decode_block(
    blocks: &BTreeMap<u8, BlockLayout>,
    packet: &[u8],
) -> Option<Vec<(String, f64)>> {
    let Ok(Message::Log(Log::Data {
        block_id, values, ..
    })) = Message::decode(Direction::Downlink, packet)
    else {
        return None;
    };
    let b = blocks.get(&block_id)?;
    let types: Vec<LogType> = b.variables.iter().map(|(_, t)| *t).collect();
    let vals = crtp::value::decode_log_values(&types, &values).ok()?;
    Some(
        b.variables
            .iter()
            .zip(vals.iter())
            .map(|((n, _), v)| (n.clone(), v.to_f64()))
            .collect(),
    )
}
