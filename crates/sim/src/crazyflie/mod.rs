//! Everything a Crazyflie's firmware answers over CRTP, emulated around the thesis core.
//!
//! A [`Crazyflie`] is one vehicle's packet interface: CRTP packets in, CRTP packets out, in
//! virtual time. The stock services (console 0, param 2, commander 3, memory 4 (with no
//! memories), log 5, localization 6, generic setpoint 7, high-level commander 8, supervisor 9,
//! platform 13, link 15) are answered here in Rust; ports 10–12 go to the [`OnboardCore`]
//! (the thesis's C core, [`crate::firmware::Firmware`], in the sim and in cfsim).
//!
//! # The radio's half duplex
//! [`Crazyflie::exchange`] is one radio transaction: an uplink packet and the ack that answers
//! it. A downlink packet only ever leaves in such an ack, one per ack, from a bounded TX queue
//! ([`TX_QUEUE_CAPACITY`] packets shared by every port, like the firmware's; log data is
//! dropped and counted when it is full, replies too). With Safelink on (`FF 05 01`), the
//! nRF51's sequence bits are honoured, by [`crtp::safelink::Responder`] (the radio chip's side
//! that radiod's fake and UDP Crazyflies answer with too): a repeated uplink packet is not
//! delivered twice and a repeated poll gets the previous ack payload again.
//! [`Crazyflie::broadcast`] is a no-ack packet: delivered, never answered. A full-duplex
//! transport (cfsim's UDP) uses [`Crazyflie::handle_uplink`] and [`Crazyflie::poll_downlink`]
//! instead.
//!
//! # How stock inputs fly the thesis core
//! The core knows only port 12: position data and a position setpoint, NED (x forward, y
//! right, z down). cflib's frame is ENU with z up (x forward, y left, z up), so every position
//! is converted with `NED = (x, −y, −z)` and yaw negated. External positions (port 6) become
//! port-12 position data; the yaw comes from the pose's quaternion when there is one, else
//! from the sim's own motion-capture yaw ([`Crazyflie::handle_mocap`]). The high-level
//! commander ([`planner`]) and the generic setpoints produce a position target that is sent
//! as a port-12 setpoint at 100 Hz with the profile's hover command as base thrust (the core's
//! thrust controller on; [`fleet::hover_base_thrust`] trims it). Velocity and hover setpoints are integrated into a moving position
//! target. Stop (type 0), the HLC stop, landings, an emergency stop and the watchdogs send
//! base thrust 0, which puts the core in its idle mode (motors off).
//!
//! A ground station that speaks port 12 channel 1 itself (radiod with thesis firmware) owns the
//! core's setpoint: each of its setpoints ends whatever stock command was active, for
//! [`GROUND_SETPOINT_HOLD`] after it the emulation sends none of its own even for a new stock
//! command (counted in `setpoints_yielded`), and after an emergency stop its setpoints are
//! refused, so the motors stay off as on the real firmware. The emulation sends the core
//! setpoints only for an active stock command (and once as the motors go on or off), never a
//! stream of idle ones: when the ground station goes quiet the core keeps its last setpoint and
//! its own position watchdog decides (fallback descent, touchdown or cut), as on a real
//! Crazyflie, where the stock commander never reaches the thesis core.
//!
//! Not flown in the sim (decoded, counted in [`Counters::rx_unsupported`], ignored): legacy
//! RPYT (port 3), manual, CPPM, altitude-hold and z-distance setpoints (they command
//! attitudes or raw thrust, which the core's position controller has no input for), uploaded
//! trajectories and spirals (no memory service), and the LPS/lighthouse localization types.
//!
//! # Invariants
//! - Sans-IO and deterministic: time is passed in, nothing reads a clock or spawns a thread.
//! - Every uplink byte string is untrusted: it is decoded with [`crtp::Message::decode`], and
//!   whatever fails is counted ([`Counters::rx_decode_errors`]), never a panic.
//! - Every queue is bounded: the TX queue at [`TX_QUEUE_CAPACITY`], log blocks at
//!   [`logging::MAX_BLOCKS`] / [`logging::MAX_OPS`].
//!
//! # Watchdogs (virtual time)
//! The stock supervisor's commander watchdog, on stock streamed setpoints (ports 3/7) only:
//! none for [`WDT_LEVEL_OUT`] → hold the last position target with zero velocity ("level
//! out"; the real one levels the attitude and keeps z, letting x/y drift: the core has no
//! attitude-only input); none for [`WDT_SHUTDOWN`] → motors off and Locked (only a new
//! `Crazyflie` clears it, as only a reboot does on the real one). It never acts on a ground
//! station's port-12 setpoints: on the real firmware the thesis app keeps the stock watchdog
//! fed while its core is not cut (`docs/sim.md`, "Who owns the core's setpoint, and the stock
//! watchdogs"). The emergency-stop watchdog: after the first keep-alive, [`ESTOP_WDT`] without
//! one is an emergency stop, which latches the motors off.

mod commander;
pub mod fleet;
pub mod logging;
pub mod onboard;
pub mod params;
pub mod planner;
mod services;
pub mod takeoff;

pub use self::onboard::{CoreLog, CoreMode, CoreReply, NullCore, OnboardCore, Payload};
pub use fleet::{Fleet, FleetConfig};
pub use logging::{LogService, Telemetry};
pub use params::ParamService;

use self::params::Effect;
use self::planner::{Finish, Segment};
use crate::sensors::{ImuSample, MocapFrame};
use crate::time::SimTime;
use arrayvec::ArrayVec;
use crtp::generic::GenericSetpoint;
use crtp::hlc::HighLevel;
use crtp::link::Link;
use crtp::localization::Localization;
use crtp::platform::Platform;
use crtp::safelink::{Received, Responder, Uplink};
use crtp::supervisor::{Supervisor, SupervisorInfo};
use crtp::value::Errno;
use crtp::{Direction, Header, Message, RawPacket, MAX_PACKET};
use std::collections::VecDeque;

/// The firmware's shared CRTP TX queue length.
pub const TX_QUEUE_CAPACITY: usize = 200;
/// A computation step's own packet (port 11 channel 1 or 3) is queued only while fewer than
/// this many packets wait in the TX queue, as `firmware/app/rfw_app.c` does: when the uplink
/// is short of acks, a state queued behind a backlog would reach the neighbours late (up to
/// the whole queue, 2 s), which slows the localization more than a skipped step does (a
/// neighbour keeps the last state it got). Skips count in
/// [`Counters::computation_tx_skipped`] and the `comp.txSkipped` log variable.
pub const COMPUTATION_TX_MAX_QUEUED: usize = 2;
/// No streamed setpoint for this long: level out and hold.
pub const WDT_LEVEL_OUT: u64 = 500_000_000;
/// No streamed setpoint for this long: motors off, Locked.
pub const WDT_SHUTDOWN: u64 = 2_000_000_000;
/// Emergency-stop watchdog timeout, once armed.
pub const ESTOP_WDT: u64 = 1_000_000_000;
/// "Connected" means a packet within this long (the firmware's radio activity timeout).
pub const LINK_TIMEOUT: u64 = 1_000_000_000;
/// The CRTP protocol version reported on platform channel 1.
pub const PROTOCOL_VERSION: i32 = 12;
/// Setpoints go to the core every this many stabilizer ticks (100 Hz at 500 Hz).
const SETPOINT_DIVIDER: u32 = 5;
/// A ground station speaking port 12 channel 1 directly (radiod with thesis firmware) owns the
/// core's setpoint for this long after each of its setpoints: the stock-input emulation sends
/// none of its own meanwhile, so the two never fight over the core (ns).
pub const GROUND_SETPOINT_HOLD: u64 = 500_000_000;
/// Most computation packets (port 11 channel 1) [`Crazyflie::drain_computation_rx`] keeps
/// between drains; an older one is dropped and counted in
/// [`Counters::computation_rx_unobserved`].
pub const COMPUTATION_RX_KEPT: usize = 64;

/// One computation packet the core received ([`Crazyflie::drain_computation_rx`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ComputationRx {
    /// The port 11 channel 1 payload, header byte removed.
    pub payload: ArrayVec<u8, MAX_PACKET>,
    /// Whether the radio chip had Safelink on when it took the packet in. Off (after a boot,
    /// until the ground station enables it) every frame that reaches it is delivered, a
    /// resend of one it already delivered too.
    pub safelink: bool,
}

/// Bytes of one radio frame.
pub type Frame = ArrayVec<u8, MAX_PACKET>;

/// The ack to one uplink packet.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Ack {
    /// The downlink packet carried in the ack, if any. `None` is an empty ack (the nRF51 puts
    /// a bare null header there without Safelink); with Safelink an empty ack is a stamped
    /// null header, because its sequence bit matters to the host.
    pub payload: Option<Frame>,
}

/// One vehicle's settings.
#[derive(Clone, Debug, PartialEq)]
pub struct CrazyflieConfig {
    /// 40-bit radio address; its low byte picks this vehicle's items out of packed positions.
    pub address: u64,
    /// Base thrust of every flying setpoint (the profile's hover command).
    pub hover_thrust: u16,
    pub tx_queue_capacity: usize,
    /// CF 2.x auto-arms (the firmware's default); `false` needs a supervisor arm first.
    pub auto_arm: bool,
    pub name: String,
    /// The localization agent number and TDMA slot the core was configured with, so that the
    /// `comp.agent` / `comp.tdmaSlot` params start out telling the truth.
    pub agent: u8,
    pub tdma_slot: u8,
}

impl Default for CrazyflieConfig {
    fn default() -> Self {
        Self {
            address: 0x00E7_E7E7_E7E7,
            hover_thrust: 40_000,
            tx_queue_capacity: TX_QUEUE_CAPACITY,
            auto_arm: true,
            name: "cf1".into(),
            agent: 0,
            tdma_slot: 0,
        }
    }
}

/// What the vehicle counted, for tests and for `crtp.*` logs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Counters {
    pub rx_packets: u64,
    pub rx_broadcasts: u64,
    /// Packets that failed to decode.
    pub rx_decode_errors: u64,
    /// Decoded but not flown in the sim (see the module docs).
    pub rx_unsupported: u64,
    /// Uplink packets and null polls Safelink recognised as repeats (the host's resends
    /// after a lost ack): a packet is not delivered again, a poll gets the previous ack.
    pub rx_duplicates: u64,
    /// The emulation's own port-12 setpoints withheld because the ground station was driving
    /// port 12 itself ([`GROUND_SETPOINT_HOLD`]).
    pub setpoints_yielded: u64,
    /// Ground port-12 setpoints dropped after an emergency stop (it latches until reboot).
    pub setpoints_refused_estop: u64,
    /// Ground port-12 setpoints that arrived after the previous one's
    /// [`GROUND_SETPOINT_HOLD`] had run out: each is a gap of more than 500 ms in the ground's
    /// setpoints (its re-sends did not survive), in which a stock command could have taken the
    /// core's setpoint over.
    pub ground_setpoint_lapses: u64,
    pub tx_packets: u64,
    /// Log data dropped because the TX queue was full.
    pub tx_log_dropped: u64,
    /// Other downlink packets dropped because the TX queue was full.
    pub tx_other_dropped: u64,
    /// Computation steps whose packet was not queued ([`COMPUTATION_TX_MAX_QUEUED`]).
    pub computation_tx_skipped: u64,
    /// Computation packets delivered to the core (port 11 channel 1, after Safelink).
    pub computation_rx: u64,
    /// Of those, the ones dropped from the observation log before anyone drained it.
    pub computation_rx_unobserved: u64,
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Stream {
    Position {
        pos: [f64; 3],
        yaw: f64,
    },
    Velocity {
        vel: [f64; 3],
        yaw_rate: f64,
    },
    Hover {
        v_body: [f64; 2],
        yaw_rate: f64,
        z: f64,
    },
    Stop,
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Source {
    None,
    Stream { sp: Stream, at: SimTime },
    High(Segment),
}

/// One simulated Crazyflie's CRTP side. See the module docs.
pub struct Crazyflie {
    cfg: CrazyflieConfig,
    core: Box<dyn OnboardCore>,
    log: LogService,
    params: ParamService,
    tx: VecDeque<RawPacket>,
    /// The radio chip's side of Safelink (the same code radiod's fake and UDP Crazyflies use).
    nrf: Responder,
    counters: Counters,
    source: Source,
    /// The position target (ENU m, yaw rad) the core was last given, when motors are on.
    target: Option<[f64; 4]>,
    motors_on: bool,
    armed: bool,
    locked: bool,
    estop: bool,
    estop_wdt: Option<SimTime>,
    /// Until when the ground station owns the core's setpoint (see [`GROUND_SETPOINT_HOLD`]).
    ground_setpoint_until: Option<SimTime>,
    last_rx: Option<SimTime>,
    last_position_enu: Option<[f64; 3]>,
    mocap_yaw_ned: f64,
    ticks: u32,
    last_tick: Option<SimTime>,
    telemetry: Telemetry,
    hl_finished: bool,
    /// The latest computation packets delivered to the core, for an observer to check
    /// (bounded at [`COMPUTATION_RX_KEPT`], oldest dropped).
    computation_rx: VecDeque<ComputationRx>,
}

impl core::fmt::Debug for Crazyflie {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Crazyflie")
            .field("name", &self.cfg.name)
            .field("counters", &self.counters)
            .field("tx_len", &self.tx.len())
            .finish_non_exhaustive()
    }
}

fn enu_to_ned(p: [f64; 3]) -> [f64; 3] {
    [p[0], -p[1], -p[2]]
}

fn finite(v: &[f32]) -> bool {
    v.iter().all(|x| x.is_finite())
}

/// Yaw (rad, about z) of a quaternion `[x, y, z, w]`.
fn quat_yaw(q: [f32; 4]) -> f64 {
    let [x, y, z, w] = q.map(f64::from);
    (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z))
}

impl Crazyflie {
    pub fn new(cfg: CrazyflieConfig, core: Box<dyn OnboardCore>) -> Self {
        Self::boot(SimTime::ZERO, cfg, core)
    }

    /// A power cycle at `now` (a fault the simulator injects, or a brown-out): the vehicle
    /// starts again as [`Crazyflie::new`] built it. Everything the firmware holds in RAM is
    /// gone: log blocks, Safelink's sequence bits (the host's next packets look new), params
    /// back to their defaults, watchdogs, the emergency-stop latch, the arming state, the
    /// counters, the TX queue; the core reboots too ([`OnboardCore::reboot`]), and the log
    /// timestamps count from the reboot again. The motors are off, and the thesis core arms
    /// again only on a takeoff's setpoint (`crtp::thesis::FLAG_ARM`).
    pub fn reboot(&mut self, now: SimTime) {
        let cfg = self.cfg.clone();
        let mut core = core::mem::replace(&mut self.core, Box::new(NullCore::default()));
        core.reboot();
        *self = Self::boot(now, cfg, core);
    }

    fn boot(now: SimTime, cfg: CrazyflieConfig, core: Box<dyn OnboardCore>) -> Self {
        let mut params = ParamService::new();
        params.set_internal("rfw.hoverThrust", f64::from(cfg.hover_thrust));
        params.set_internal("comp.agent", f64::from(cfg.agent));
        params.set_internal("comp.tdmaSlot", f64::from(cfg.tdma_slot));
        let mut cf = Self {
            armed: cfg.auto_arm,
            tx: VecDeque::with_capacity(cfg.tx_queue_capacity.min(TX_QUEUE_CAPACITY)),
            cfg,
            core,
            log: LogService::booted_at(now),
            params,
            nrf: Responder::new(),
            counters: Counters::default(),
            source: Source::None,
            target: None,
            motors_on: false,
            locked: false,
            estop: false,
            estop_wdt: None,
            ground_setpoint_until: None,
            last_rx: None,
            last_position_enu: None,
            mocap_yaw_ned: 0.0,
            ticks: 0,
            last_tick: None,
            telemetry: Telemetry::default(),
            hl_finished: true,
            computation_rx: VecDeque::new(),
        };
        // The thrust controller on, as the HLC flights need (the core's default too).
        cf.send_core(now, 10, 2, &[1], false);
        let banner = format!("SYS: Crazyflie sim {} (thesis core)\n", cf.cfg.name);
        cf.console(&banner);
        cf
    }

    pub fn config(&self) -> &CrazyflieConfig {
        &self.cfg
    }

    pub fn counters(&self) -> Counters {
        self.counters
    }

    /// The computation packets (port 11 channel 1) delivered to the core since the last
    /// drain, oldest first: what a checker uses to see that no packet arrived twice. At most
    /// [`COMPUTATION_RX_KEPT`] are kept.
    pub fn drain_computation_rx(&mut self) -> impl Iterator<Item = ComputationRx> + '_ {
        self.computation_rx.drain(..)
    }

    pub fn params(&self) -> &ParamService {
        &self.params
    }

    pub fn log_service(&self) -> &LogService {
        &self.log
    }

    pub fn telemetry(&self) -> &Telemetry {
        &self.telemetry
    }

    pub fn core(&self) -> &dyn OnboardCore {
        self.core.as_ref()
    }

    pub fn tx_len(&self) -> usize {
        self.tx.len()
    }

    pub fn is_locked(&self) -> bool {
        self.locked
    }

    pub fn is_emergency_stopped(&self) -> bool {
        self.estop
    }

    pub fn motors_enabled(&self) -> bool {
        self.motors_on
    }

    /// The position target (ENU m, yaw rad) while the motors are on.
    pub fn target_enu(&self) -> Option<[f64; 4]> {
        self.target
    }

    /// Writes console text (split into CRTP-sized pieces).
    pub fn console(&mut self, text: &str) {
        for chunk in text.as_bytes().chunks(crtp::MAX_PAYLOAD) {
            let mut t = ArrayVec::new();
            let _ = t.try_extend_from_slice(chunk);
            self.push(
                &Message::Console(crtp::console::Console::Text { text: t }),
                false,
            );
        }
    }

    fn push(&mut self, msg: &Message, is_log_data: bool) {
        let Ok(mut raw) = msg.encode() else {
            self.counters.tx_other_dropped += 1;
            return;
        };
        // The firmware's own headers carry link bits 0.
        raw.header.link_bits = 0;
        self.push_raw(raw, is_log_data);
    }

    fn push_raw(&mut self, raw: RawPacket, is_log_data: bool) {
        if self.tx.len() >= self.cfg.tx_queue_capacity {
            if is_log_data {
                self.counters.tx_log_dropped += 1;
            } else {
                self.counters.tx_other_dropped += 1;
            }
            return;
        }
        self.tx.push_back(raw);
    }

    /// Full duplex: the next downlink packet, if any (cfsim's UDP sends them as produced).
    pub fn poll_downlink(&mut self) -> Option<RawPacket> {
        let p = self.tx.pop_front()?;
        self.counters.tx_packets += 1;
        Some(p)
    }

    /// One radio transaction: `uplink` arrives, and the ack carries at most one queued
    /// downlink packet. Safelink's sequence bits are handled like the nRF51 does.
    pub fn exchange(&mut self, now: SimTime, uplink: &[u8]) -> Ack {
        if uplink.is_empty() || uplink.len() > MAX_PACKET {
            // No radio carries it.
            self.counters.rx_decode_errors += 1;
            return Ack::default();
        }
        self.last_rx = Some(now);
        if let Received::Packet { next_ack, uplink } = self.nrf.handle_packet(uplink) {
            match uplink {
                Uplink::Packet(frame) => self.deliver(now, &frame),
                Uplink::Duplicate | Uplink::RepeatedPoll => self.counters.rx_duplicates += 1,
                Uplink::Poll => {}
            }
            if next_ack {
                match self.poll_downlink() {
                    Some(p) => self.nrf.set_next_ack(p.to_bytes()),
                    // Without Safelink an empty ack carries nothing.
                    None if !self.nrf.enabled() => return Ack::default(),
                    None => self.nrf.set_next_ack(Frame::from_iter([0xF3])),
                }
            }
        }
        // Safelink's control echo, or the ack the host has not had yet.
        Ack {
            payload: Some(self.nrf.last_ack().clone()),
        }
    }

    /// A no-ack packet (the broadcast address): delivered, never answered, outside Safelink.
    pub fn broadcast(&mut self, now: SimTime, bytes: &[u8]) {
        self.counters.rx_broadcasts += 1;
        self.last_rx = Some(now);
        self.deliver(now, bytes);
    }

    /// Full duplex: one uplink packet (no ack, no Safelink); replies queue for
    /// [`Crazyflie::poll_downlink`].
    pub fn handle_uplink(&mut self, now: SimTime, bytes: &[u8]) {
        self.last_rx = Some(now);
        self.deliver(now, bytes);
    }

    fn deliver(&mut self, now: SimTime, bytes: &[u8]) {
        let Some(&first) = bytes.first() else {
            self.counters.rx_decode_errors += 1;
            return;
        };
        let header = Header::from_byte(first);
        if header.is_null() {
            return; // link-level only; no CRTP data
        }
        self.counters.rx_packets += 1;
        let port = header.port.get();
        if (10..=12).contains(&port) {
            // The core owns these layouts, including their error replies.
            let payload = bytes.get(1..).unwrap_or_default();
            if Message::decode(Direction::Uplink, bytes).is_err() {
                self.counters.rx_decode_errors += 1;
            }
            if port == 11 && header.channel.get() == 1 {
                self.counters.computation_rx += 1;
                if self.computation_rx.len() >= COMPUTATION_RX_KEPT {
                    self.computation_rx.pop_front();
                    self.counters.computation_rx_unobserved += 1;
                }
                let mut kept = ArrayVec::new();
                let _ = kept.try_extend_from_slice(payload);
                self.computation_rx.push_back(ComputationRx {
                    payload: kept,
                    safelink: self.nrf.enabled(),
                });
            }
            if port == 12 && header.channel.get() == 1 {
                if self.estop || self.locked {
                    // Motors stay off after an emergency stop, whoever asks.
                    self.counters.setpoints_refused_estop += 1;
                    return;
                }
                if self.ground_setpoint_until.is_some_and(|t| now >= t) {
                    self.counters.ground_setpoint_lapses += 1;
                }
                self.ground_setpoint_until = Some(now.saturating_add_nanos(GROUND_SETPOINT_HOLD));
                // The newest command wins: whatever stock command came before is over, so
                // the emulation has nothing of its own to resume when the ground goes quiet
                // (the core's watchdog decides then, as on the real firmware).
                self.source = Source::None;
                self.hl_finished = true;
                self.target = None;
                self.motors_on = false;
            }
            self.send_core(now, port, header.channel.get(), payload, true);
            return;
        }
        let msg = match Message::decode(Direction::Uplink, bytes) {
            Ok(m) => m,
            Err(_) => {
                self.counters.rx_decode_errors += 1;
                // An unknown log control command is answered ENOEXEC, as the firmware does.
                if port == 5 && header.channel.get() == 1 {
                    if let Some(&cmd) = bytes.get(1) {
                        let block_id = bytes.get(2).copied().unwrap_or(0);
                        self.push(
                            &Message::Log(crtp::log::Log::ControlReply {
                                command: cmd,
                                block_id,
                                result: Errno::Enoexec,
                            }),
                            false,
                        );
                    }
                }
                return;
            }
        };
        let b = |i: usize| bytes.get(i).copied().unwrap_or(0);
        self.dispatch(now, msg, (b(2), b(3)));
    }

    fn send_core(&mut self, now: SimTime, port: u8, channel: u8, payload: &[u8], reply: bool) {
        let r = self.core.handle_packet(now, port, channel, payload);
        if r.status == 0 {
            // Keep the params that mirror core state true when the ground writes port 10
            // directly.
            match (port, channel, payload) {
                (10, 0, [0x01, ty]) => self.params.set_internal("rfw.ctrlType", f64::from(*ty)),
                (10, 2, [en]) => self.params.set_internal("rfw.thrustCtrl", f64::from(*en)),
                _ => {}
            }
        }
        if !reply {
            return;
        }
        if let (Some(body), Some(p), Some(c)) =
            (r.reply, crtp::Port::new(port), crtp::Channel::new(channel))
        {
            let mut pl = ArrayVec::new();
            let _ = pl.try_extend_from_slice(&body);
            self.push_raw(
                RawPacket {
                    header: Header {
                        port: p,
                        channel: c,
                        link_bits: 0,
                    },
                    payload: pl,
                },
                false,
            );
        }
    }

    /// `request_bytes`: payload bytes 1 and 2 of the request, which the HLC reply echoes.
    fn dispatch(&mut self, now: SimTime, msg: Message, request_bytes: (u8, u8)) {
        match msg {
            Message::Log(m) => {
                if let Some(r) = self.log.handle(now, &m) {
                    self.push(&Message::Log(r), false);
                }
            }
            Message::Param(m) => {
                let (reply, changed) = self.params.handle(&m);
                if let Some(c) = changed {
                    self.apply_param(now, c.effect);
                }
                if let Some(r) = reply {
                    self.push(&Message::Param(r), false);
                }
            }
            Message::Link(l) => self.link(l),
            Message::Platform(p) => self.platform(now, p),
            Message::Supervisor(s) => self.supervisor(now, s),
            Message::Localization(l) => self.localization(now, l),
            Message::GenericSetpoint(g) => self.generic(now, g),
            Message::HighLevel(h) => self.high_level(now, h, request_bytes),
            Message::Commander(_) => self.counters.rx_unsupported += 1,
            Message::Mem(m) => self.mem(m),
            // Console, mem and unknown ports: nothing on board answers them here.
            _ => self.counters.rx_unsupported += 1,
        }
    }

    fn apply_param(&mut self, now: SimTime, effect: Effect) {
        let p = &self.params;
        let mut buf: ArrayVec<u8, 30> = ArrayVec::new();
        let (port, ch) = match effect {
            Effect::None => return,
            Effect::Pid(i) => {
                buf.push(0x01);
                buf.push(i);
                for g in p.pid_gains(i) {
                    let _ = buf.try_extend_from_slice(&g.to_le_bytes());
                }
                (10, 1)
            }
            Effect::ControllerType => {
                buf.push(0x01);
                buf.push(p.get("rfw.ctrlType") as u8);
                (10, 0)
            }
            Effect::ThrustControl => {
                buf.push(p.get("rfw.thrustCtrl") as u8);
                (10, 2)
            }
            Effect::ComputationEnable => {
                buf.push(0x00);
                buf.push(p.get("comp.enable") as u8);
                (11, 2)
            }
            Effect::ComputationRate => {
                buf.push(0x02);
                let _ = buf.try_extend_from_slice(&(p.get("comp.rate") as u16).to_le_bytes());
                (11, 2)
            }
            Effect::Localization => {
                buf.push(0x01);
                buf.push(0x01);
                for n in ["comp.stepH", "comp.k1", "comp.k2", "comp.k3"] {
                    let _ = buf.try_extend_from_slice(&(p.get(n) as f32).to_le_bytes());
                }
                buf.push(p.get("comp.agent") as u8);
                buf.push(p.get("comp.tdmaSlot") as u8);
                (11, 2)
            }
        };
        // The param write has its own reply (the echo); the core's reply would be a second
        // answer nobody asked for, so only its status is kept (in the core's counters).
        self.send_core(now, port, ch, &buf, false);
    }

    /// One world step. On an IMU sample (the 500 Hz stabilizer tick) the commander runs, the
    /// core steps and returns the motor commands; log blocks and the computation are polled
    /// every step.
    pub fn step(
        &mut self,
        now: SimTime,
        imu: Option<&ImuSample>,
        battery_v: f32,
    ) -> Option<[u16; 4]> {
        let mut motors = None;
        if let Some(imu) = imu {
            let dt_s = self.last_tick.map_or(0.002, |t| {
                now.as_nanos().saturating_sub(t.as_nanos()) as f64 * 1e-9
            });
            self.last_tick = Some(now);
            let target = self.command(now, dt_s);
            let on = target.is_some();
            let changed = on != self.motors_on;
            self.target = target;
            self.ticks = self.ticks.wrapping_add(1);
            let ground_owns = self.ground_setpoint_until.is_some_and(|t| now < t);
            // The emulation refreshes the core's setpoint only while a stock command is
            // active (and once on a motors on/off change). Without one it sends nothing: a
            // stream of its own "motors off" setpoints would switch off a core that a ground
            // station left in its position-watchdog fallback, 500 ms after the ground's last
            // setpoint (a free fall from the fallback's height).
            let due = changed
                || (self.ticks.is_multiple_of(SETPOINT_DIVIDER)
                    && !matches!(self.source, Source::None));
            if ground_owns {
                if due {
                    self.counters.setpoints_yielded += 1;
                }
            } else if due {
                self.send_setpoint(now, on);
            }
            motors = Some(self.core.step_500hz(now, imu, battery_v));
            if let Some((channel, out)) = self.core.computation_step(now) {
                // The app's rule: a state that would wait behind others is stale by the time
                // it leaves; it is skipped, and the next step's (fresher) goes instead.
                if self.tx.len() >= COMPUTATION_TX_MAX_QUEUED {
                    self.counters.computation_tx_skipped += 1;
                } else {
                    let mut pl = ArrayVec::new();
                    let _ = pl.try_extend_from_slice(&out);
                    self.push_raw(
                        RawPacket {
                            header: Header {
                                port: crtp::Port::COMPUTATION,
                                channel: crtp::Channel::new(channel).unwrap_or(crtp::Channel::C1),
                                link_bits: 0,
                            },
                            payload: pl,
                        },
                        true,
                    );
                }
            }
            // Body FRD (NED) to the stock firmware's FLU: y and z flip.
            let (g, a) = (imu.gyro_body_rad_s(), imu.accel_body_m_s2());
            self.telemetry.gyro_dps = [g.x, -g.y, -g.z].map(|v| v.to_degrees() as f32);
            self.telemetry.acc_g = [a.x, -a.y, -a.z].map(|v| (v / 9.80665) as f32);
            self.refresh_telemetry(now, battery_v);
        }
        // The firmware drops its log blocks when the link has been silent for a second.
        if let Some(t) = self.last_rx {
            if now.as_nanos().saturating_sub(t.as_nanos()) > LINK_TIMEOUT
                && self.log.block_count() > 0
            {
                self.log.reset();
                self.tx.clear();
            }
        }
        let mut out = Vec::new();
        self.log.poll(now, &self.telemetry, &mut |m| out.push(m));
        for m in out {
            self.push(&Message::Log(m), true);
        }
        motors
    }

    /// The vehicle's true position (NED m), for the sim-only `sim.*` log variables.
    pub fn set_truth_ned(&mut self, p: [f64; 3]) {
        self.telemetry.truth_enu_m = [p[0] as f32, -p[1] as f32, -p[2] as f32];
    }

    /// This agent's measured range to the localization target (m).
    pub fn set_range(&mut self, now: SimTime, range_m: f32) {
        self.core.set_range(now, range_m);
    }

    fn refresh_telemetry(&mut self, now: SimTime, battery_v: f32) {
        let c = self.core.log();
        let bits = self.supervisor_bits();
        let t = &mut self.telemetry;
        let (p, v, a) = (c.position_ned_m, c.velocity_ned_m_s, c.attitude_rad);
        t.position_enu_m = if c.have_position {
            [p[0], -p[1], -p[2]]
        } else {
            self.last_position_enu
                .map_or([0.0; 3], |q| q.map(|x| x as f32))
        };
        t.velocity_enu_m_s = [v[0], -v[1], -v[2]];
        t.attitude_enu_deg = [a[0].to_degrees(), -a[1].to_degrees(), -a[2].to_degrees()];
        // ENU/FLU is NED/FRD turned half a turn about x, on both sides of the rotation, which
        // conjugates the quaternion by that turn: its y and z components flip.
        let q = <crate::Quat as crate::QuatExt>::from_euler(
            f64::from(a[0]),
            f64::from(a[1]),
            f64::from(a[2]),
        );
        t.attitude_enu_quat = [q.i as f32, -q.j as f32, -q.k as f32, q.w as f32];
        // ctrltarget is what the controller tracks: the ground station's port-12 setpoint while
        // it owns the core's setpoint, else the emulated stock commander's target.
        let ground_owns = self.ground_setpoint_until.is_some_and(|u| now < u);
        let tg = if ground_owns {
            let [x, y, z, yaw] = c.setpoint.map(f64::from);
            [x, -y, -z, -yaw]
        } else {
            self.target.unwrap_or([0.0; 4])
        };
        t.target_enu = [
            tg[0] as f32,
            tg[1] as f32,
            tg[2] as f32,
            tg[3].to_degrees() as f32,
        ];
        t.battery_v = battery_v;
        // A 1S LiPo from 3.0 V (empty) to 4.2 V (full), as the stock level estimate reads it.
        t.battery_level_pct = (((battery_v - 3.0) / 1.2).clamp(0.0, 1.0) * 100.0) as u8;
        t.pm_state = if battery_v < 3.1 { 3 } else { 0 };
        t.connected = self
            .last_rx
            .is_some_and(|r| now.as_nanos().saturating_sub(r.as_nanos()) <= LINK_TIMEOUT);
        // No radio channel model here: a strong, steady link (radiod's model can override).
        t.rssi_dbm_abs = if t.connected { 40 } else { 0 };
        t.armed = self.armed;
        t.core = c;
        t.tx_dropped = (self.counters.tx_log_dropped + self.counters.tx_other_dropped) as u32;
        t.computation_tx_skipped = self.counters.computation_tx_skipped as u32;
        t.rx_errors = self.counters.rx_decode_errors as u32;
        t.supervisor_bits = bits;
    }
}

#[cfg(test)]
mod tests;
