//! The gateway's sans-IO core for one Crazyflie: which client sent what, and what radiod does
//! with it. No sockets, no clock (`now` is passed in), no tokio.
//!
//! - [`GatewayCore::handle_datagram`] classifies one client datagram into an [`Uplink`]:
//!   answered here (the scan probe, link echo, both TOCs from the session's startup report,
//!   a log RESET), a request to the vehicle whose reply goes back to the client, a packet
//!   that moves the vehicle (it needs the lease: [`LeaseNeed`]), the emergency stop, or a
//!   refusal with its reason.
//! - Log blocks are renumbered: a client's block ids are its own (cflib numbers from 0, as
//!   radiod's startup does from 1), and each maps to a vehicle id from [`BLOCK_IDS`]. A
//!   client can create, start, stop, delete and reset only its own blocks; data of a block
//!   goes to its client only, under the client's id ([`GatewayCore::handle_log_data`]).
//! - Clients are keyed by source address, at most [`CoreConfig::max_clients`], and forgotten
//!   after [`CoreConfig::idle_timeout`] of silence ([`GatewayCore::poll_idle`]), which gives
//!   back their blocks and says whether they were driving.
//!
//! # Invariants
//! - A vehicle block id belongs to at most one client, and is handed out again only after the
//!   vehicle confirmed its deletion (or the delete failed: the next startup's RESET clears it).
//! - Only the driver (the client whose moving packets the lease covers) gets [`Uplink::Control`]
//!   with [`LeaseNeed::Held`]; a second client's moving packets are refused, never forwarded.
//! - The emergency stop is never refused, whoever sends it and whoever drives.

use std::collections::{BTreeMap, BTreeSet};
use std::net::SocketAddr;
use std::ops::RangeInclusive;
use std::time::Duration;

use crtp::header::{Channel, Header, Port};
use crtp::log::Log;
use crtp::message::Service;
use crtp::param::Param;
use crtp::safelink::Frame;
use crtp::value::Errno;

use crate::fleet::{InitReport, PilotIntent};

/// Vehicle log block ids the gateway hands out. Startup numbers its blocks from 1 and the
/// gRPC Log service takes the lowest free id from 0x40 (`server::log::FIRST_API_BLOCK`); a
/// Crazyflie holds 16 blocks at most, so neither ever reaches 0xC0.
pub const BLOCK_IDS: RangeInclusive<u8> = 0xC0..=0xFF;
/// Blocks one client may hold at once (the firmware's own limit, `LOG_MAX_BLOCKS`; the
/// vehicle refuses with ENOMEM when all clients and radiod together want more).
pub const MAX_CLIENT_BLOCKS: usize = 16;
/// What the log TOC's info reply says of the vehicle: the firmware's `LOG_MAX_BLOCKS` and
/// `LOG_MAX_OPS` (the cache holds the TOC, not these).
pub const LOG_MAX_BLOCKS: u8 = 16;
pub const LOG_MAX_OPS: u8 = 128;
/// A console notice (a refusal) goes to one client at most this often.
pub const NOTICE_INTERVAL: Duration = Duration::from_secs(1);

const LOG_DELETE: u8 = 0x02;
const LOG_START: u8 = 0x03;
const LOG_STOP: u8 = 0x04;
const LOG_RESET: u8 = 0x05;
const LOG_CREATE_V2: u8 = 0x06;
const LOG_APPEND_V2: u8 = 0x07;
const LOG_START_V2: u8 = 0x08;

/// Params radiod configures and flies by, `group.name`, a trailing `*` matching any rest:
/// the thesis firmware's controller selection and thrust controller and its computation
/// (startup writes them over ports 10 and 11), the controller gains (port 10 channel 1), and
/// the stock firmware's controller, estimator, motor stop and high-level-commander switch,
/// which radiod's commander and its reported state assume. A client's write of one is not
/// written (`docs/gateway.md`, "Params radiod owns").
pub const RADIOD_PARAMS: &[&str] = &[
    "rfw.ctrlType",
    "rfw.thrustCtrl",
    "comp.*",
    "pid_*",
    "stabilizer.controller",
    "stabilizer.estimator",
    "stabilizer.stop",
    "commander.enHighLevel",
    "kalman.resetEstimation",
];

/// Whether `group.name` is one of [`RADIOD_PARAMS`].
pub fn is_radiod_param(group: &str, name: &str) -> bool {
    let full = format!("{group}.{name}");
    RADIOD_PARAMS.iter().any(|p| match p.strip_suffix('*') {
        Some(prefix) => full.starts_with(prefix),
        None => full == *p,
    })
}

const PARAM_MISC_SET_BY_NAME: u8 = 0x00;
const PARAM_MISC_PERSISTENT_STORE: u8 = 0x03;
const PARAM_MISC_PERSISTENT_CLEAR: u8 = 0x05;

/// The null packet's header as the nRF answers a poll (port 15, channel 3).
const NULL_REPLY: u8 = 0xF3;

/// Settings of one vehicle's gateway.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CoreConfig {
    pub max_clients: usize,
    pub idle_timeout: Duration,
}

/// What a request's reply needs on its way back.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReplyKind {
    /// The reply goes to the client unchanged.
    AsIs,
    /// A log control reply: the vehicle's block id becomes the client's again.
    LogControl {
        command: u8,
        client_block: u8,
        vehicle_block: u8,
    },
    /// A param read standing in for a refused write ([`Uplink::ParamRefused`]): its reply
    /// becomes the write's, carrying the value the vehicle still has.
    ReadAsWrite,
}

/// The payload bytes a reply starts with.
pub type Expect = arrayvec::ArrayVec<u8, { crtp::MAX_PAYLOAD }>;

/// The first `n` payload bytes of `packet` (header first).
fn echo(packet: &[u8], n: usize) -> Expect {
    packet.iter().skip(1).take(n).copied().collect()
}

/// A packet that moves the vehicle: whether the client still needs the lease.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LeaseNeed {
    /// The client is the driver: its lease covers this (the caller renews it).
    Held,
    /// Nobody drives through the gateway: take the lease for this client first
    /// ([`GatewayCore::lease_taken`]) or refuse it.
    Acquire,
}

/// Why a datagram is not forwarded: told to the client on its console port.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Refusal {
    /// Another gateway client drives this vehicle.
    OtherDriver,
    /// Ports 10-12 are radiod's own (controller, computation, its setpoints and positions).
    RadiodPort(u8),
    /// A radio command for the dongle (Safelink, channel, rate, power): radiod owns the radio.
    RadioCommand,
    /// The platform's continuous-wave test would jam the channel every vehicle shares.
    ContinuousWave,
    /// The first TOC commands (v1, 8-bit ids), which cflib uses only for protocol versions
    /// below 4; radiod's Crazyflies all speak v2.
    TocV1,
    /// The vehicle's startup has not finished: its TOCs are not known yet.
    NotReady,
    /// A malformed packet (empty, or its id bytes missing).
    Malformed,
}

impl Refusal {
    pub fn message(self) -> String {
        match self {
            Refusal::OtherDriver => "another gateway client flies this Crazyflie".into(),
            Refusal::RadiodPort(p) => format!("port {p} is radiod's own"),
            Refusal::RadioCommand => "radio settings belong to radiod".into(),
            Refusal::ContinuousWave => "continuous wave would jam the shared channel".into(),
            Refusal::TocV1 => "TOC v1 commands are not served (protocol version 4+)".into(),
            Refusal::NotReady => "the Crazyflie is still connecting".into(),
            Refusal::Malformed => "malformed packet".into(),
        }
    }
}

/// What to do with one datagram.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Uplink {
    /// Answer the client with this packet (header first).
    Reply(Frame),
    /// Send to the vehicle and wait for the reply on the same port and channel whose payload
    /// starts with `expect`; hand it to [`GatewayCore::handle_reply`].
    Request {
        packet: Frame,
        expect: Expect,
        kind: ReplyKind,
    },
    /// A log RESET: delete the client's blocks on the vehicle (each a request of
    /// [`ReplyKind::LogControl`]) and answer the client with `reply` at once.
    Reset {
        deletes: Vec<Uplink>,
        reply: Frame,
    },
    /// Send once, no reply expected, no lease needed.
    Send(Frame),
    /// Moves the vehicle.
    Control {
        packet: Frame,
        lease: LeaseNeed,
    },
    /// Stop the motors now (localization's emergency stop): always done.
    EmergencyStop,
    /// A change to one of [`RADIOD_PARAMS`] (`name`): not made. `then` is what answers the
    /// client as the firmware would for a write that did not take (the param's value as it
    /// is, or an `EACCES`), so cflib carries on with the vehicle's value; the client is told
    /// why on its console.
    ParamRefused {
        then: Box<Uplink>,
        name: String,
    },
    Refused(Refusal),
    /// Nothing to do (the console port upward, the link's sink).
    Ignored,
}

/// A datagram not taken.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum Rejected {
    #[error("{0} clients are served already")]
    TooManyClients(usize),
}

/// A client forgotten after its silence.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Gone {
    pub addr: SocketAddr,
    /// It drove the vehicle: its lease ends.
    pub was_driver: bool,
    /// Deletes of its blocks on the vehicle (requests of [`ReplyKind::LogControl`]).
    pub deletes: Vec<Uplink>,
}

#[derive(Debug, Clone)]
struct Client {
    last_heard: Duration,
    /// Client block id → vehicle block id.
    blocks: BTreeMap<u8, u8>,
    /// When it was last told something on its console port.
    last_notice: Option<Duration>,
}

/// One Crazyflie's gateway state (module docs).
#[derive(Debug, Clone)]
pub struct GatewayCore {
    config: CoreConfig,
    clients: BTreeMap<SocketAddr, Client>,
    /// Vehicle block id → (client, client block id).
    owners: BTreeMap<u8, (SocketAddr, u8)>,
    /// Vehicle ids whose delete is on its way: not handed out until it is confirmed.
    retiring: BTreeSet<u8>,
    driver: Option<SocketAddr>,
    /// Datagrams refused because the client table was full.
    pub rejected: u64,
    /// Log data of a vehicle block no client owns any more (a late sample after a delete).
    pub orphan_log_data: u64,
}

fn frame(bytes: &[u8]) -> Frame {
    bytes.iter().copied().take(crtp::MAX_PACKET).collect()
}

fn encoded<S: Service>(m: &S) -> Option<Frame> {
    m.to_raw().ok().map(|r| r.to_bytes())
}

fn log_control_reply(command: u8, block: u8, result: Errno) -> Frame {
    frame(&[
        Header::new(Port::LOG, Channel::C1).to_byte(),
        command,
        block,
        result.code(),
    ])
}

impl GatewayCore {
    pub fn new(config: CoreConfig) -> GatewayCore {
        GatewayCore {
            config,
            clients: BTreeMap::new(),
            owners: BTreeMap::new(),
            retiring: BTreeSet::new(),
            driver: None,
            rejected: 0,
            orphan_log_data: 0,
        }
    }

    /// The clients served now.
    pub fn clients(&self) -> impl Iterator<Item = SocketAddr> + '_ {
        self.clients.keys().copied()
    }

    /// The client whose moving packets the lease covers.
    pub fn driver(&self) -> Option<SocketAddr> {
        self.driver
    }

    /// The lease was taken for `addr` (after [`LeaseNeed::Acquire`]).
    pub fn lease_taken(&mut self, addr: SocketAddr) {
        if self.clients.contains_key(&addr) {
            self.driver = Some(addr);
        }
    }

    /// The driver's lease ended (expired, preempted, released): nobody drives.
    pub fn lease_lost(&mut self) {
        self.driver = None;
    }

    /// Whether `addr` may be told something on its console now (at most every
    /// [`NOTICE_INTERVAL`]); counts as telling it.
    pub fn take_notice(&mut self, now: Duration, addr: SocketAddr) -> bool {
        let Some(c) = self.clients.get_mut(&addr) else {
            return false;
        };
        match c.last_notice {
            Some(t) if now.saturating_sub(t) < NOTICE_INTERVAL => false,
            _ => {
                c.last_notice = Some(now);
                true
            }
        }
    }

    /// One datagram from `from`. `report`: the session's latest startup report (the TOCs),
    /// `None` while it connects.
    pub fn handle_datagram(
        &mut self,
        now: Duration,
        from: SocketAddr,
        bytes: &[u8],
        report: Option<&InitReport>,
    ) -> Result<Uplink, Rejected> {
        let Some((&h, payload)) = bytes.split_first() else {
            return Ok(Uplink::Ignored);
        };
        if payload.len() > crtp::MAX_PAYLOAD {
            return Ok(Uplink::Refused(Refusal::Malformed));
        }
        let header = Header::from_byte(h);
        // A bare null is cflib's scan probe (or a poll): answered, and no client is made of it.
        if h == 0xFF && payload.is_empty() {
            if let Some(c) = self.clients.get_mut(&from) {
                c.last_heard = now;
            }
            return Ok(Uplink::Reply(frame(&[NULL_REPLY])));
        }
        match self.clients.get_mut(&from) {
            Some(c) => c.last_heard = now,
            None => {
                if self.clients.len() >= self.config.max_clients {
                    self.rejected += 1;
                    return Err(Rejected::TooManyClients(self.clients.len()));
                }
                self.clients.insert(
                    from,
                    Client {
                        last_heard: now,
                        blocks: BTreeMap::new(),
                        last_notice: None,
                    },
                );
            }
        }
        let request = |prefix: usize| Uplink::Request {
            packet: frame(bytes),
            expect: echo(bytes, prefix),
            kind: ReplyKind::AsIs,
        };
        let ch = header.channel.get();
        Ok(match header.port {
            Port::CONSOLE => Uplink::Ignored,
            Port::PARAM => match ch {
                0 => self.param_toc(payload, report),
                // Read [id u16], write [id u16, value]: the reply echoes the id.
                1 if payload.len() >= 2 => request(2),
                2 if payload.len() >= 2 => match report {
                    None => Uplink::Refused(Refusal::NotReady),
                    Some(r) => match radiod_param_by_id(r, payload) {
                        Some(name) => refused_write(bytes, name),
                        None => request(2),
                    },
                },
                // Misc (set by name, extended types, persistence): the reply echoes the command.
                3 if !payload.is_empty() => match report {
                    None => Uplink::Refused(Refusal::NotReady),
                    Some(r) => refused_misc(r, payload).unwrap_or_else(|| request(1)),
                },
                _ => Uplink::Refused(Refusal::Malformed),
            },
            Port::COMMANDER | Port::GENERIC_SETPOINT | Port::HIGH_LEVEL => {
                self.control(from, bytes)
            }
            Port::MEM => match ch {
                // Count [1], details [2, id], ...: the reply echoes command and id.
                0 if !payload.is_empty() => request(payload.len().min(2)),
                // Read [id, addr u32, len], write [id, addr u32, data]: id and address echoed.
                1 | 2 if payload.len() >= 5 => request(5),
                _ => Uplink::Refused(Refusal::Malformed),
            },
            Port::LOG => match ch {
                0 => self.log_toc(payload, report),
                1 => self.log_control(from, payload),
                _ => Uplink::Ignored,
            },
            Port::LOCALIZATION => match (ch, payload.first()) {
                // The generic channel's type 3: the emergency stop.
                (1, Some(3)) => Uplink::EmergencyStop,
                // External position/pose, and the rest of the generic channel (the estop
                // watchdog among it): they steer the vehicle.
                _ => self.control(from, bytes),
            },
            Port::SUPERVISOR => match (ch, payload.first()) {
                // A query's reply is its info byte with bit 7 set.
                (0, Some(&info)) => Uplink::Request {
                    packet: frame(bytes),
                    expect: [info | 0x80].into_iter().collect(),
                    kind: ReplyKind::AsIs,
                },
                (1, Some(0x03)) => Uplink::EmergencyStop,
                // Arm, recover, the estop watchdog: they move the vehicle (or let it).
                (1, Some(_)) => self.control(from, bytes),
                _ => Uplink::Refused(Refusal::Malformed),
            },
            Port::CONTROLLER | Port::COMPUTATION | Port::THESIS_COMMANDER => {
                Uplink::Refused(Refusal::RadiodPort(header.port.get()))
            }
            Port::PLATFORM => match (ch, payload.first()) {
                (0, Some(0)) => Uplink::Refused(Refusal::ContinuousWave),
                // Arming (1) and crash recovery (2), the supervisor's older form.
                (0, Some(1 | 2)) => self.control(from, bytes),
                (0, Some(_)) => Uplink::Send(frame(bytes)),
                // Version queries: the reply echoes the command.
                (1, Some(_)) => request(1),
                // The app channel: no reply to wait for.
                (2, _) => Uplink::Send(frame(bytes)),
                _ => Uplink::Refused(Refusal::Malformed),
            },
            Port::LINK => match ch {
                // cflib's latency ping, every 100 ms: answered here (what it measures is the
                // way to radiod), and it keeps the client alive.
                0 => Uplink::Reply(frame(bytes)),
                // The source request: the vehicle's own answer (its identity text).
                1 => request(0),
                2 => Uplink::Ignored,
                _ => Uplink::Refused(Refusal::RadioCommand),
            },
            _ => Uplink::Send(frame(bytes)),
        })
    }

    fn control(&mut self, from: SocketAddr, bytes: &[u8]) -> Uplink {
        let packet = frame(bytes);
        match self.driver {
            Some(d) if d == from => Uplink::Control {
                packet,
                lease: LeaseNeed::Held,
            },
            // cflib ends every link with a zero setpoint: from a client that never flew it
            // stops nothing of its own, and it must not stop what another client flies.
            _ if is_stop(bytes) => Uplink::Ignored,
            Some(_) => Uplink::Refused(Refusal::OtherDriver),
            None => Uplink::Control {
                packet,
                lease: LeaseNeed::Acquire,
            },
        }
    }

    fn param_toc(&self, payload: &[u8], report: Option<&InitReport>) -> Uplink {
        let Some(r) = report else {
            return Uplink::Refused(Refusal::NotReady);
        };
        let toc = &r.param_toc;
        let m = match payload {
            [0x03] => Param::TocGetInfoV2Reply {
                count: toc.info.count,
                crc: toc.info.crc,
            },
            [0x02, lo, hi] => match toc.get(u16::from_le_bytes([*lo, *hi])) {
                Some(e) => Param::TocGetItemV2Reply {
                    id: e.id,
                    param_type: e.ty,
                    group: e.group,
                    name: e.name,
                },
                None => Param::TocGetItemV2OutOfRange {},
            },
            [0x00 | 0x01, ..] => return Uplink::Refused(Refusal::TocV1),
            _ => return Uplink::Refused(Refusal::Malformed),
        };
        encoded(&m).map_or(Uplink::Refused(Refusal::Malformed), Uplink::Reply)
    }

    fn log_toc(&self, payload: &[u8], report: Option<&InitReport>) -> Uplink {
        let Some(r) = report else {
            return Uplink::Refused(Refusal::NotReady);
        };
        let toc = &r.log_toc;
        let m = match payload {
            [0x03] => Log::TocGetInfoV2Reply {
                count: toc.info.count,
                crc: toc.info.crc,
                max_blocks: LOG_MAX_BLOCKS,
                max_ops: LOG_MAX_OPS,
            },
            [0x02, lo, hi] => match toc.get(u16::from_le_bytes([*lo, *hi])) {
                Some(e) => Log::TocGetItemV2Reply {
                    id: e.id,
                    log_type: e.ty,
                    group: e.group,
                    name: e.name,
                },
                None => Log::TocGetItemV2OutOfRange {},
            },
            [0x00 | 0x01, ..] => return Uplink::Refused(Refusal::TocV1),
            _ => return Uplink::Refused(Refusal::Malformed),
        };
        encoded(&m).map_or(Uplink::Refused(Refusal::Malformed), Uplink::Reply)
    }

    fn free_block_id(&self) -> Option<u8> {
        BLOCK_IDS
            .into_iter()
            .find(|id| !self.owners.contains_key(id) && !self.retiring.contains(id))
    }

    /// A delete of `vehicle` (a block `client_block` of the client had): it retires until the
    /// vehicle confirms.
    fn retire(&mut self, vehicle: u8, client_block: u8) -> Uplink {
        self.owners.remove(&vehicle);
        self.retiring.insert(vehicle);
        Uplink::Request {
            packet: frame(&[
                Header::new(Port::LOG, Channel::C1).to_byte(),
                LOG_DELETE,
                vehicle,
            ]),
            expect: [LOG_DELETE, vehicle].into_iter().collect(),
            kind: ReplyKind::LogControl {
                command: LOG_DELETE,
                client_block,
                vehicle_block: vehicle,
            },
        }
    }

    fn log_control(&mut self, from: SocketAddr, payload: &[u8]) -> Uplink {
        let Some((&command, rest)) = payload.split_first() else {
            return Uplink::Refused(Refusal::Malformed);
        };
        if command == LOG_RESET {
            let blocks = self
                .clients
                .get_mut(&from)
                .map(|c| std::mem::take(&mut c.blocks))
                .unwrap_or_default();
            let deletes = blocks
                .into_iter()
                .map(|(client_block, vehicle)| self.retire(vehicle, client_block))
                .collect();
            return Uplink::Reset {
                deletes,
                reply: log_control_reply(LOG_RESET, 0, Errno::Ok),
            };
        }
        let Some((&client_block, args)) = rest.split_first() else {
            return Uplink::Refused(Refusal::Malformed);
        };
        let known = [
            LOG_DELETE,
            LOG_START,
            LOG_STOP,
            LOG_CREATE_V2,
            LOG_APPEND_V2,
            LOG_START_V2,
        ];
        if !known.contains(&command) {
            // Unknown commands (the v1 create/append among them): the firmware's own answer.
            return Uplink::Reply(log_control_reply(command, client_block, Errno::Enoexec));
        }
        let Some(client) = self.clients.get_mut(&from) else {
            return Uplink::Ignored;
        };
        let mapped = client.blocks.get(&client_block).copied();
        let vehicle = match (command, mapped) {
            (LOG_CREATE_V2, Some(_)) => {
                return Uplink::Reply(log_control_reply(command, client_block, Errno::Eexist));
            }
            (LOG_CREATE_V2, None) => {
                let full = client.blocks.len() >= MAX_CLIENT_BLOCKS;
                match self.free_block_id() {
                    Some(id) if !full => {
                        if let Some(c) = self.clients.get_mut(&from) {
                            c.blocks.insert(client_block, id);
                        }
                        self.owners.insert(id, (from, client_block));
                        id
                    }
                    _ => {
                        return Uplink::Reply(log_control_reply(
                            command,
                            client_block,
                            Errno::Enomem,
                        ));
                    }
                }
            }
            (LOG_DELETE, Some(v)) => {
                client.blocks.remove(&client_block);
                return self.retire(v, client_block);
            }
            (_, Some(v)) => v,
            (_, None) => {
                return Uplink::Reply(log_control_reply(command, client_block, Errno::Enoent));
            }
        };
        let mut packet = Frame::new();
        packet.push(Header::new(Port::LOG, Channel::C1).to_byte());
        packet.push(command);
        packet.push(vehicle);
        let _ = packet.try_extend_from_slice(args);
        Uplink::Request {
            packet,
            expect: [command, vehicle].into_iter().collect(),
            kind: ReplyKind::LogControl {
                command,
                client_block,
                vehicle_block: vehicle,
            },
        }
    }

    /// The vehicle's reply to a request of `kind`, as the client gets it.
    pub fn handle_reply(&mut self, from: SocketAddr, kind: ReplyKind, reply: &[u8]) -> Frame {
        match kind {
            ReplyKind::AsIs => frame(reply),
            // The read's reply [id u16, status, value] as the write's [id u16, value].
            ReplyKind::ReadAsWrite => match reply {
                [_, lo, hi, 0, value @ ..] => {
                    let mut f = frame(&[Header::new(Port::PARAM, Channel::C2).to_byte(), *lo, *hi]);
                    let _ = f.try_extend_from_slice(value);
                    f
                }
                _ => frame(reply),
            },
            ReplyKind::LogControl {
                command,
                client_block,
                vehicle_block,
            } => {
                let result = reply.get(3).copied().map_or(Errno::Eio, Errno::from_code);
                match command {
                    LOG_CREATE_V2 if !result.is_ok() && result != Errno::Eexist => {
                        self.forget_block(from, client_block, vehicle_block);
                    }
                    LOG_DELETE => {
                        self.retiring.remove(&vehicle_block);
                    }
                    _ => {}
                }
                let mut f = frame(reply);
                if let Some(b) = f.get_mut(2) {
                    *b = client_block;
                }
                f
            }
        }
    }

    /// A request of `kind` got no reply (the vehicle gone, a full queue).
    pub fn handle_request_failed(&mut self, from: SocketAddr, kind: ReplyKind) {
        if let ReplyKind::LogControl {
            command,
            client_block,
            vehicle_block,
        } = kind
        {
            match command {
                LOG_CREATE_V2 => self.forget_block(from, client_block, vehicle_block),
                // Left to the next startup's RESET; the id can be handed out again, as a
                // create of a block still there is answered EEXIST and taken as success.
                LOG_DELETE => {
                    self.retiring.remove(&vehicle_block);
                }
                _ => {}
            }
        }
    }

    fn forget_block(&mut self, from: SocketAddr, client_block: u8, vehicle_block: u8) {
        if self.owners.get(&vehicle_block) == Some(&(from, client_block)) {
            self.owners.remove(&vehicle_block);
            if let Some(c) = self.clients.get_mut(&from) {
                c.blocks.remove(&client_block);
            }
        }
    }

    /// A log data packet of vehicle block `vehicle_block`: to whom, as which packet.
    pub fn handle_log_data(
        &mut self,
        vehicle_block: u8,
        timestamp_ms: u32,
        data: &[u8],
    ) -> Option<(SocketAddr, Frame)> {
        let Some(&(addr, client_block)) = self.owners.get(&vehicle_block) else {
            if BLOCK_IDS.contains(&vehicle_block) {
                self.orphan_log_data += 1;
            }
            return None;
        };
        let [t0, t1, t2, _] = timestamp_ms.to_le_bytes();
        let mut f = Frame::new();
        f.push(Header::new(Port::LOG, Channel::C2).to_byte());
        let _ = f.try_extend_from_slice(&[client_block, t0, t1, t2]);
        let _ = f.try_extend_from_slice(data);
        Some((addr, f))
    }

    /// Clients silent for the idle timeout are forgotten, with what that undoes.
    pub fn poll_idle(&mut self, now: Duration) -> Vec<Gone> {
        let idle: Vec<SocketAddr> = self
            .clients
            .iter()
            .filter(|(_, c)| now.saturating_sub(c.last_heard) >= self.config.idle_timeout)
            .map(|(a, _)| *a)
            .collect();
        idle.into_iter()
            .filter_map(|addr| {
                let c = self.clients.remove(&addr)?;
                let was_driver = self.driver == Some(addr);
                if was_driver {
                    self.driver = None;
                }
                let deletes = c
                    .blocks
                    .into_iter()
                    .map(|(client_block, vehicle)| self.retire(vehicle, client_block))
                    .collect();
                Some(Gone {
                    addr,
                    was_driver,
                    deletes,
                })
            })
            .collect()
    }

    /// When the next client could go idle, if any is served.
    pub fn poll_timeout(&self) -> Option<Duration> {
        self.clients
            .values()
            .map(|c| c.last_heard + self.config.idle_timeout)
            .min()
    }
}

/// The `group.name` of the param whose id starts `payload`, if it is one of
/// [`RADIOD_PARAMS`].
fn radiod_param_by_id(report: &InitReport, payload: &[u8]) -> Option<String> {
    let [lo, hi, ..] = payload else { return None };
    let e = report.param_toc.get(u16::from_le_bytes([*lo, *hi]))?;
    is_radiod_param(e.group.as_str(), e.name.as_str()).then(|| format!("{}.{}", e.group, e.name))
}

/// A write (`bytes`: header, id u16, value) of a param radiod owns: the vehicle is asked for
/// the value instead, and its reply answers the write ([`ReplyKind::ReadAsWrite`]).
fn refused_write(bytes: &[u8], name: String) -> Uplink {
    let (lo, hi) = (bytes.get(1).copied(), bytes.get(2).copied());
    let (Some(lo), Some(hi)) = (lo, hi) else {
        return Uplink::Refused(Refusal::Malformed);
    };
    Uplink::ParamRefused {
        then: Box::new(Uplink::Request {
            packet: frame(&[Header::new(Port::PARAM, Channel::C1).to_byte(), lo, hi]),
            expect: [lo, hi].into_iter().collect(),
            kind: ReplyKind::ReadAsWrite,
        }),
        name,
    }
}

/// A misc command (set by name; persistence store or clear) that would change a param radiod
/// owns: answered with `EACCES` here, as the firmware answers one it may not change.
fn refused_misc(report: &InitReport, payload: &[u8]) -> Option<Uplink> {
    let (&command, rest) = payload.split_first()?;
    let header = Header::new(Port::PARAM, Channel::C3).to_byte();
    let eacces = Errno::Eacces.code();
    match command {
        PARAM_MISC_SET_BY_NAME => {
            // [group NUL name NUL type value]
            let mut parts = rest.splitn(3, |b| *b == 0);
            let group = std::str::from_utf8(parts.next()?).ok()?;
            let name = std::str::from_utf8(parts.next()?).ok()?;
            parts.next()?;
            if !is_radiod_param(group, name) {
                return None;
            }
            let names = group.len() + name.len() + 2;
            let mut f = frame(&[header, command]);
            let _ = f.try_extend_from_slice(rest.get(..names)?);
            let _ = f.try_push(eacces);
            Some(Uplink::ParamRefused {
                then: Box::new(Uplink::Reply(f)),
                name: format!("{group}.{name}"),
            })
        }
        PARAM_MISC_PERSISTENT_STORE | PARAM_MISC_PERSISTENT_CLEAR => {
            let name = radiod_param_by_id(report, rest)?;
            let f = frame(&[header, command, *rest.first()?, *rest.get(1)?, eacces]);
            Some(Uplink::ParamRefused {
                then: Box::new(Uplink::Reply(f)),
                name,
            })
        }
        _ => None,
    }
}

/// A packet that only stops the motors or a stream: a zero-thrust commander setpoint (what
/// cflib sends as it closes a link), the generic stop setpoint, the notify-setpoint-stop, the
/// high-level commander's STOP.
fn is_stop(bytes: &[u8]) -> bool {
    let Some((&h, p)) = bytes.split_first() else {
        return false;
    };
    let header = Header::from_byte(h);
    match (header.port, header.channel.get()) {
        (Port::COMMANDER, 0) => p.len() == 14 && p.get(12..14) == Some(&[0, 0][..]),
        (Port::GENERIC_SETPOINT, 0 | 1) => p.first() == Some(&0),
        (Port::HIGH_LEVEL, _) => p.first() == Some(&3),
        _ => false,
    }
}

/// What a driver's moving packet asks for, for the session that follows the flight
/// (`fleet::core` `pilot.rs`); `None` for what moves nothing (stops, arming, positions).
/// `height_m`: the vehicle's height now (world, up), for a relative takeoff.
pub fn pilot_intent(bytes: &[u8], height_m: f32) -> Option<PilotIntent> {
    use crtp::hlc::HighLevel as H;
    let (&h, _) = bytes.split_first()?;
    let header = Header::from_byte(h);
    if is_stop(bytes) {
        return None;
    }
    match header.port {
        Port::HIGH_LEVEL => {
            let m = crtp::Message::decode(crtp::Direction::Uplink, bytes).ok()?;
            let crtp::Message::HighLevel(hl) = m else {
                return None;
            };
            match hl {
                H::Takeoff { height_m: z, .. } | H::Takeoff2 { height_m: z, .. } => {
                    Some(PilotIntent::Takeoff { height_m: z })
                }
                H::TakeoffWithVelocity {
                    height_m: z,
                    height_is_relative,
                    ..
                } => Some(PilotIntent::Takeoff {
                    height_m: if height_is_relative { height_m + z } else { z },
                }),
                H::Land { .. } | H::Land2 { .. } | H::LandWithVelocity { .. } => {
                    Some(PilotIntent::Land)
                }
                H::GoTo { .. } | H::GoTo2 { .. } | H::Spiral { .. } => Some(PilotIntent::Move),
                H::StartTrajectory { .. } | H::StartTrajectory2 { .. } => Some(PilotIntent::Move),
                _ => None,
            }
        }
        Port::COMMANDER => Some(PilotIntent::Move),
        // Notify-setpoint-stop (channel 1) hands the vehicle to the high-level commander.
        Port::GENERIC_SETPOINT if header.channel.get() == 0 => Some(PilotIntent::Move),
        _ => None,
    }
}

/// Console packets (port 0) carrying `line` and its newline, 30 bytes each.
pub fn console_packets(line: &str) -> Vec<Frame> {
    let mut text = line.as_bytes().to_vec();
    text.push(b'\n');
    text.chunks(crtp::MAX_PAYLOAD)
        .map(|chunk| {
            let mut f = Frame::new();
            f.push(Header::new(Port::CONSOLE, Channel::C0).to_byte());
            let _ = f.try_extend_from_slice(chunk);
            f
        })
        .collect()
}

#[cfg(test)]
mod tests;
