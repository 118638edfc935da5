//! [`UdpAir`]: an [`Air`] whose Crazyflies are `cfsim` vehicles (or anything else speaking
//! cflib's `udp://` transport), reached over UDP in real time.
//!
//! A [`SimRadio`](super::sim::SimRadio) over this air is what radiod's scheduler drives for
//! `udp://` Crazyflies: the scheduler, Safelink and the sessions run unchanged, as over a
//! Crazyradio. Each Crazyflie gets one non-blocking [`UdpSocket`] connected to its `host:port`
//! and a synthetic radio [`Target`] ([`UdpAir::target_for`]) by which the scheduler addresses
//! it. The wire is cflib's: one CRTP packet per datagram, header byte first (docs/cfsim.md).
//!
//! # The half-duplex radio over a full-duplex wire
//! cfsim sends every downlink packet as soon as its vehicle produces it; the scheduler takes
//! downlink only in acks. So this air plays the Crazyflie's nRF51:
//! - **Downlink**: datagrams from the vehicle wait in a per-Crazyflie FIFO of
//!   [`UdpAirConfig::queue_capacity`] packets (200, the firmware's TX queue). When it is full
//!   the **oldest** packet is dropped and counted ([`UdpLinkStats::downlink_dropped`]). Each
//!   ack carries the oldest waiting packet, or a null packet (`0xF3`) when none waits.
//! - **Safelink** (`FF 05 01`) is answered here, as the nRF51 answers it without the STM32: the
//!   request is echoed and both sequence bits restart. Afterwards the up bit drops repeated
//!   uplink packets (a resend after an ack the scheduler did not get) and the down bit repeats
//!   the previous ack payload, exactly as over the air. The link bits are cleared before a
//!   packet goes out as a datagram, so the vehicle sees plain CRTP.
//! - **Null polls** are answered from the FIFO and never forwarded.
//!
//! # "No ack": measured round trips
//! UDP has no acknowledgement. The air measures the link instead: every
//! [`UdpAirConfig::probe_interval`] (10 ms) it sends the vehicle a link echo (port 15 ch 0,
//! which cfsim and the firmware answer with the same bytes) carrying [`PROBE_MAGIC`] and a
//! sequence number; an echo that comes back resolves its probe as answered, one that has not
//! come back after [`UdpAirConfig::probe_timeout`] (20 ms) as lost. At most
//! [`MAX_PROBES_IN_FLIGHT`] are outstanding (beyond, the oldest counts as lost). An exchange
//! is acked, and its packet delivered, while the latest resolved probe was answered;
//! otherwise the packet is not delivered and [`Air::uplink`] returns `None`, so Safelink sends
//! it again, as after a lost radio packet. With loss p up and q down, a probe comes back with
//! (1 − p)(1 − q), and the link state alternates at that rate: the scheduler's ack rate over
//! UDP is that measured round-trip rate (a packet sent while the state is good can still be
//! lost, unseen, on its way up). The probes are also the uplink activity that keeps cfsim's log
//! blocks running (they stop after 1 s without any, like the firmware's); the echo answers are
//! not queued. When cfsim is not running (or stops), every probe is lost, the scheduler sees
//! unacked exchanges and then a lost link, reconnects with a new handshake, and the session
//! goes `Lost` and back.
//!
//! # Timing
//! [`UdpAir::timing`] is the [`SimTiming`] to give the radio: about 50 µs per exchange (a
//! loopback datagram each way), no settings control transfers, and no broadcast.
//! [`UdpAir::dongle`] is a dongle without broadcast, so the scheduler sends every position
//! and emergency stop unicast: a datagram goes to one vehicle only, and cfsim's vehicles would
//! pick packed items by address bytes that this air's synthetic addresses do not match.
//! ([`Air::broadcast`] is implemented all the same: one datagram per vehicle on the channel.)
//!
//! # Adding and removing links while the radio runs
//! The link table is shared: [`UdpAir::handle`] gives a cloneable [`UdpAirHandle`] that adds
//! ([`UdpAirHandle::add`]) and removes ([`UdpAirHandle::remove`]) links while the air is
//! inside a [`SimRadio`](super::sim::SimRadio) that a scheduler task drives. The table holds
//! at most [`UdpAirConfig::max_links`] links (at most [`MAX_UDP_CRAZYFLIES`]); a new link takes
//! the lowest free synthetic target, so a removed link's target is reused.
//!
//! # Invariants
//! - Nothing here blocks: the sockets are non-blocking and each call reads at most
//!   [`UdpAirConfig::queue_capacity`] + [`MAX_DRAIN_EXTRA`] datagrams per socket.
//! - The link table's lock is held only for table updates and non-blocking socket calls;
//!   name lookups and socket setup happen outside it ([`UdpAirHandle::add`] resolves the host
//!   with tokio's resolver, off the runtime's worker threads).
//! - No panics on any datagram: oversize or empty ones are counted and dropped.
//! - Only this module's sockets: the scheduler and sessions stay transport-agnostic.

use std::collections::{BTreeMap, VecDeque};
use std::io::ErrorKind;
use std::net::{SocketAddr, ToSocketAddrs, UdpSocket};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};
use std::time::Duration;

use crtp::safelink::{Frame, Received, Responder, Uplink};
use crtp::uri::{Address, DataRate, RadioChannel, UdpUri};

use super::sim::{Air, SimDongle, SimTiming};
use super::Target;

/// The CRTP header without Safelink's two link bits (the bits themselves are
/// `crtp::safelink::Responder`'s).
const NOT_LINK_BITS: u8 = 0xF3;
/// Safelink's sequence bits, for the tests' hand-made headers.
#[cfg(test)]
const UP_BIT: u8 = 0x08;
#[cfg(test)]
const DOWN_BIT: u8 = 0x04;
/// The null packet the "nRF" answers with when nothing waits.
const NULL_ACK: u8 = 0xF3;
/// Datagrams read per socket and call beyond the queue's capacity, so that a flooding peer
/// cannot hold the scheduler (the rest wait in the OS buffer for the next call).
pub const MAX_DRAIN_EXTRA: usize = 64;
/// Most Crazyflies one air carries: the synthetic addresses use the low byte, 1–255.
pub const MAX_UDP_CRAZYFLIES: usize = 255;
/// The first payload bytes of the air's own link-echo probes: an echo answer that starts so
/// is the air's, not the session's (whose latency echoes are forwarded and queued as usual).
pub const PROBE_MAGIC: [u8; 3] = *b"rdq";
/// Probes outstanding per link at most (bounds the table; the oldest beyond counts as lost).
pub const MAX_PROBES_IN_FLIGHT: usize = 4;
/// The link-echo header (port 15, channel 0).
const ECHO_HEADER: u8 = 0xF0;
/// The channel and rate of every synthetic target (any valid pair would do).
const CHANNEL: u8 = 80;

fn is_null(header: u8) -> bool {
    header & NOT_LINK_BITS == NOT_LINK_BITS
}

/// How a [`UdpAir`] behaves.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct UdpAirConfig {
    /// Downlink packets waiting per Crazyflie; drop-oldest beyond.
    pub queue_capacity: usize,
    /// A probe not answered within this is lost (loopback and cfsim's loop answer in a few
    /// ms).
    pub probe_timeout: Duration,
    /// Send a probe this often.
    pub probe_interval: Duration,
    /// Most links at once; more is [`UdpAirError::Full`]. Capped at [`MAX_UDP_CRAZYFLIES`].
    pub max_links: usize,
}

impl Default for UdpAirConfig {
    fn default() -> Self {
        UdpAirConfig {
            queue_capacity: 200,
            probe_timeout: Duration::from_millis(20),
            probe_interval: Duration::from_millis(10),
            max_links: MAX_UDP_CRAZYFLIES,
        }
    }
}

/// Why a link could not be set up.
#[derive(Debug, thiserror::Error)]
pub enum UdpAirError {
    /// The host name could not be looked up.
    #[error("{uri}: cannot resolve the host: {source}")]
    Resolve {
        uri: String,
        #[source]
        source: std::io::Error,
    },
    /// The lookup succeeded but gave no address.
    #[error("{uri}: the host resolves to no address")]
    NoAddress { uri: String },
    /// The socket could not be bound or connected (an unreachable network, no IPv6, …).
    #[error("{uri}: socket: {source}")]
    Socket {
        uri: String,
        #[source]
        source: std::io::Error,
    },
    /// A link to this URI exists already.
    #[error("{uri} is already on this air")]
    Duplicate { uri: String },
    /// The table holds [`UdpAirConfig::max_links`] links already.
    #[error("at most {max} udp:// Crazyflies")]
    Full { max: usize },
}

/// Counters of one link.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct UdpLinkStats {
    /// Datagrams sent to the vehicle (packets and probes).
    pub sent: u64,
    /// Of those, link-echo probes.
    pub probes: u64,
    /// Probes whose echo came back in time, and probes resolved as lost.
    pub probes_answered: u64,
    pub probes_lost: u64,
    /// Datagrams received from the vehicle.
    pub received: u64,
    /// Received null packets: liveness only, not queued.
    pub nulls_received: u64,
    /// Downlink packets dropped because the queue was full (the oldest goes).
    pub downlink_dropped: u64,
    /// Datagrams that were empty or longer than 32 bytes.
    pub malformed: u64,
    /// Uplink packets Safelink recognised as repeats (not sent again).
    pub duplicates: u64,
    /// Exchanges answered "no ack" because the latest resolved probe was lost.
    pub not_acked: u64,
    /// `send` failures (an ICMP port unreachable from a vehicle that is not there, …).
    pub send_errors: u64,
}

#[derive(Debug)]
struct UdpLink {
    uri: UdpUri,
    peer: SocketAddr,
    socket: UdpSocket,
    target: Target,
    queue: VecDeque<Frame>,
    last_heard: Option<Duration>,
    last_sent: Option<Duration>,
    /// Probes in flight: sequence number and when sent, oldest first.
    probes: VecDeque<(u32, Duration)>,
    next_probe_seq: u32,
    last_probe_at: Option<Duration>,
    /// The latest resolved probe was answered.
    good: bool,
    // The nRF side of Safelink.
    nrf: Responder,
    stats: UdpLinkStats,
}

impl UdpLink {
    fn send(&mut self, now: Duration, bytes: &[u8]) {
        match self.socket.send(bytes) {
            Ok(_) => self.stats.sent += 1,
            Err(_) => self.stats.send_errors += 1,
        }
        self.last_sent = Some(now);
    }

    /// Resolve overdue probes and send the next one when due.
    fn tick(&mut self, now: Duration, cfg: &UdpAirConfig) {
        while let Some(&(_, at)) = self.probes.front() {
            if now.saturating_sub(at) <= cfg.probe_timeout {
                break;
            }
            self.probes.pop_front();
            self.stats.probes_lost += 1;
            self.good = false;
        }
        let due = self
            .last_probe_at
            .is_none_or(|t| now.saturating_sub(t) >= cfg.probe_interval);
        if !due {
            return;
        }
        if self.probes.len() >= MAX_PROBES_IN_FLIGHT {
            self.probes.pop_front();
            self.stats.probes_lost += 1;
            self.good = false;
        }
        let seq = self.next_probe_seq;
        self.next_probe_seq = seq.wrapping_add(1);
        let mut bytes = [0u8; 8];
        bytes[0] = ECHO_HEADER;
        bytes[1..4].copy_from_slice(&PROBE_MAGIC);
        bytes[4..8].copy_from_slice(&seq.to_le_bytes());
        self.stats.probes += 1;
        self.send(now, &bytes);
        self.probes.push_back((seq, now));
        self.last_probe_at = Some(now);
    }

    /// An echo of one of our probes: resolve it. `false`: not a probe echo.
    fn probe_answer(&mut self, bytes: &[u8]) -> bool {
        let is_probe = bytes.len() == 8
            && bytes
                .first()
                .is_some_and(|h| h & NOT_LINK_BITS == ECHO_HEADER)
            && bytes.get(1..4) == Some(&PROBE_MAGIC[..]);
        if !is_probe {
            return false;
        }
        let seq = bytes
            .get(4..8)
            .and_then(|b| <[u8; 4]>::try_from(b).ok())
            .map(u32::from_le_bytes);
        if let Some(i) = self.probes.iter().position(|(s, _)| Some(*s) == seq) {
            // Older probes still in flight were overtaken: lost or late, either way resolved
            // by their timeout, not here.
            self.probes.remove(i);
            self.stats.probes_answered += 1;
            self.good = true;
        }
        true
    }

    /// Read what the vehicle sent since the last call (bounded; see the module invariants).
    fn drain(&mut self, now: Duration, capacity: usize) {
        let mut buf = [0u8; 64];
        for _ in 0..capacity.saturating_add(MAX_DRAIN_EXTRA) {
            let n = match self.socket.recv(&mut buf) {
                Ok(n) => n,
                Err(e) if e.kind() == ErrorKind::WouldBlock => break,
                // ConnectionRefused (the ICMP answer to a datagram nobody took) and the like:
                // nothing was heard; try again next call.
                Err(_) => break,
            };
            let Some(bytes) = buf.get(..n) else { break };
            let Ok(frame) = Frame::try_from(bytes) else {
                self.stats.malformed += 1;
                continue;
            };
            let Some(&h) = frame.first() else {
                self.stats.malformed += 1;
                continue;
            };
            self.stats.received += 1;
            self.last_heard = Some(now);
            if is_null(h) {
                self.stats.nulls_received += 1;
                continue;
            }
            if self.probe_answer(&frame) {
                continue;
            }
            if self.queue.len() >= capacity.max(1) {
                self.queue.pop_front();
                self.stats.downlink_dropped += 1;
            }
            self.queue.push_back(frame);
        }
    }

    /// The next ack payload: the oldest waiting packet or a null (the Responder stamps it).
    fn next_ack(&mut self) -> Frame {
        self.queue.pop_front().unwrap_or_else(|| {
            let mut f = Frame::new();
            f.push(NULL_ACK);
            f
        })
    }

    /// A packet that reached the "nRF": forward it (unless it is a repeat or a poll) and
    /// return the ack payload.
    fn receive(&mut self, now: Duration, bytes: &[u8]) -> Frame {
        let Received::Packet { next_ack, uplink } = self.nrf.handle_packet(bytes) else {
            return self.nrf.last_ack().clone();
        };
        match uplink {
            Uplink::Packet(f) => self.send(now, &f),
            Uplink::Duplicate => self.stats.duplicates += 1,
            Uplink::Poll | Uplink::RepeatedPoll => {}
        }
        if next_ack {
            let next = self.next_ack();
            self.nrf.set_next_ack(next);
        }
        self.nrf.last_ack().clone()
    }
}

/// The link table, by synthetic address.
type Links = BTreeMap<Address, UdpLink>;

/// The table, whoever held the lock last: a panic elsewhere leaves it consistent (every
/// update is a single insert or remove).
fn lock(links: &Mutex<Links>) -> MutexGuard<'_, Links> {
    links.lock().unwrap_or_else(PoisonError::into_inner)
}

fn uri_name(uri: &UdpUri) -> String {
    format!("udp://{}:{}", uri.host(), uri.port())
}

/// A socket to `peer`, non-blocking (no table involved).
fn open_socket(name: &str, peer: SocketAddr) -> Result<UdpSocket, UdpAirError> {
    let local: SocketAddr = if peer.is_ipv4() {
        (std::net::Ipv4Addr::UNSPECIFIED, 0).into()
    } else {
        (std::net::Ipv6Addr::UNSPECIFIED, 0).into()
    };
    let sock_err = |source| UdpAirError::Socket {
        uri: name.to_owned(),
        source,
    };
    let socket = UdpSocket::bind(local).map_err(sock_err)?;
    socket.connect(peer).map_err(sock_err)?;
    socket.set_nonblocking(true).map_err(sock_err)?;
    Ok(socket)
}

/// A URI already on the air is refused (one link per vehicle).
fn refuse_duplicate(links: &Mutex<Links>, uri: &UdpUri) -> Result<(), UdpAirError> {
    if lock(links).values().any(|l| &l.uri == uri) {
        return Err(UdpAirError::Duplicate { uri: uri_name(uri) });
    }
    Ok(())
}

/// The first address a lookup of `uri`'s host gave.
fn first_address(
    uri: &UdpUri,
    found: std::io::Result<impl Iterator<Item = SocketAddr>>,
) -> Result<SocketAddr, UdpAirError> {
    found
        .map_err(|source| UdpAirError::Resolve {
            uri: uri_name(uri),
            source,
        })?
        .next()
        .ok_or_else(|| UdpAirError::NoAddress { uri: uri_name(uri) })
}

/// Open a socket to `peer` and put the link in the table under the lowest free target.
fn insert_link(
    links: &Mutex<Links>,
    max_links: usize,
    uri: &UdpUri,
    peer: SocketAddr,
) -> Result<Target, UdpAirError> {
    let name = uri_name(uri);
    let max = max_links.min(MAX_UDP_CRAZYFLIES);
    // Cheap checks first, so a refused add opens no socket; repeated under the lock below.
    let check = |table: &Links| -> Result<Target, UdpAirError> {
        if table.values().any(|l| &l.uri == uri) {
            return Err(UdpAirError::Duplicate { uri: name.clone() });
        }
        (0..max)
            .filter_map(UdpAir::target_for)
            .find(|t| !table.contains_key(&t.address))
            .ok_or(UdpAirError::Full { max })
    };
    check(&lock(links))?;
    let socket = open_socket(&name, peer)?;
    let mut table = lock(links);
    let target = check(&table)?;
    table.insert(
        target.address,
        UdpLink {
            uri: uri.clone(),
            peer,
            socket,
            target,
            queue: VecDeque::new(),
            last_heard: None,
            last_sent: None,
            probes: VecDeque::new(),
            next_probe_seq: 0,
            last_probe_at: None,
            good: false,
            nrf: Responder::new(),
            stats: UdpLinkStats::default(),
        },
    );
    Ok(target)
}

/// Crazyflies over UDP, as a simulated radio's air. See the module docs.
#[derive(Debug)]
pub struct UdpAir {
    config: UdpAirConfig,
    links: Arc<Mutex<Links>>,
}

/// Adds and removes the links of a [`UdpAir`] while it runs (module docs). Cheap to clone;
/// every clone shares the one table.
#[derive(Debug, Clone)]
pub struct UdpAirHandle {
    max_links: usize,
    links: Arc<Mutex<Links>>,
}

impl UdpAirHandle {
    /// Resolve `uri`'s host (with tokio's resolver: the runtime is not blocked), open a socket
    /// to it and give it the lowest free synthetic target, which is returned. The scheduler
    /// reaches the vehicle by that target from now on.
    pub async fn add(&self, uri: &UdpUri) -> Result<Target, UdpAirError> {
        refuse_duplicate(&self.links, uri)?;
        let found = tokio::net::lookup_host((uri.host(), uri.port())).await;
        let peer = first_address(uri, found)?;
        insert_link(&self.links, self.max_links, uri, peer)
    }

    /// Take `uri`'s link off the air (its socket closes) and return the target it had, which
    /// the next [`UdpAirHandle::add`] may reuse. `None`: no such link.
    pub fn remove(&self, uri: &UdpUri) -> Option<Target> {
        let mut table = lock(&self.links);
        let address = table
            .iter()
            .find_map(|(a, l)| (&l.uri == uri).then_some(*a))?;
        table.remove(&address).map(|l| l.target)
    }

    /// The target of `uri`'s link, if it has one.
    pub fn target_of(&self, uri: &UdpUri) -> Option<Target> {
        lock(&self.links)
            .values()
            .find_map(|l| (&l.uri == uri).then_some(l.target))
    }

    /// How many links the air has.
    pub fn len(&self) -> usize {
        lock(&self.links).len()
    }

    /// Whether the air has no link.
    pub fn is_empty(&self) -> bool {
        lock(&self.links).is_empty()
    }
}

impl UdpAir {
    /// An air without links; add them with [`UdpAir::add`] or through [`UdpAir::handle`].
    pub fn new(config: UdpAirConfig) -> UdpAir {
        UdpAir {
            config,
            links: Arc::new(Mutex::new(BTreeMap::new())),
        }
    }

    /// A handle that adds and removes links of this air, also once it is inside a radio.
    pub fn handle(&self) -> UdpAirHandle {
        UdpAirHandle {
            max_links: self.config.max_links,
            links: Arc::clone(&self.links),
        }
    }

    /// The radio timing that fits UDP on one machine (module docs).
    pub fn timing() -> SimTiming {
        SimTiming {
            exchange: Duration::from_micros(50),
            exchange_lost_extra: Duration::from_micros(500),
            broadcast: Duration::from_micros(50),
            broadcast_pair: Duration::from_micros(100),
            control_transfer_pa: Duration::ZERO,
            control_transfer_cr2: Duration::ZERO,
        }
    }

    /// The dongle to imitate: no broadcast, so everything goes unicast (module docs).
    pub fn dongle() -> SimDongle {
        SimDongle::PaNoBroadcast
    }

    /// The synthetic target of the `index`-th link (0-based): channel 80, 2M, address
    /// `E7E7E7E7xx` with `xx = index + 1`.
    pub fn target_for(index: usize) -> Option<Target> {
        let low = u64::try_from(index.checked_add(1)?)
            .ok()
            .filter(|l| *l <= 0xFF)?;
        Some(Target {
            channel: RadioChannel::new(CHANNEL)?,
            rate: DataRate::Rate2M,
            address: Address::new(0x00E7_E7E7_E700 | low)?,
        })
    }

    /// Open a socket to `uri` and give it the lowest free synthetic target, which is
    /// returned. Resolves the host once, here, synchronously (a name lookup may block
    /// briefly: use [`UdpAirHandle::add`] on a runtime).
    pub fn add(&mut self, uri: &UdpUri) -> Result<Target, UdpAirError> {
        refuse_duplicate(&self.links, uri)?;
        let peer = first_address(uri, (uri.host(), uri.port()).to_socket_addrs())?;
        insert_link(&self.links, self.config.max_links, uri, peer)
    }

    /// Counters of the link at `address`.
    pub fn stats(&self, address: Address) -> Option<UdpLinkStats> {
        lock(&self.links).get(&address).map(|l| l.stats)
    }

    /// Where the link at `address` sends its datagrams.
    pub fn peer(&self, address: Address) -> Option<SocketAddr> {
        lock(&self.links).get(&address).map(|l| l.peer)
    }

    /// How many links the air has.
    pub fn len(&self) -> usize {
        lock(&self.links).len()
    }

    /// Whether the air has no link.
    pub fn is_empty(&self) -> bool {
        lock(&self.links).is_empty()
    }
}

impl Air for UdpAir {
    fn uplink(
        &mut self,
        now: Duration,
        address: Address,
        channel: RadioChannel,
        rate: DataRate,
        bytes: &[u8],
    ) -> Option<Frame> {
        let cfg = self.config;
        let mut table = lock(&self.links);
        let link = table.get_mut(&address)?;
        if link.target.channel != channel || link.target.rate != rate {
            return None;
        }
        link.drain(now, cfg.queue_capacity);
        link.tick(now, &cfg);
        if !link.good {
            // The latest probe did not come back: the packet is not delivered (no ack), as
            // over a radio link that is losing packets now.
            link.stats.not_acked += 1;
            return None;
        }
        Some(link.receive(now, bytes))
    }

    fn broadcast(
        &mut self,
        now: Duration,
        channel: RadioChannel,
        rate: DataRate,
        bytes: &[u8],
        reaches: &mut dyn FnMut(Address) -> bool,
    ) {
        let mut f: Frame = bytes.iter().copied().collect();
        if let Some(b) = f.first_mut() {
            *b &= NOT_LINK_BITS;
        }
        for (a, link) in lock(&self.links).iter_mut() {
            if link.target.channel == channel && link.target.rate == rate && reaches(*a) {
                link.send(now, &f);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::radio::sim::{SimRadio, SimRadioConfig};
    use crate::radio::Radio;

    fn ms(n: u64) -> Duration {
        Duration::from_millis(n)
    }

    /// A fake vehicle: a bound socket on loopback, and the air linked to it.
    fn pair() -> (UdpSocket, UdpAir, Target) {
        let peer = UdpSocket::bind("127.0.0.1:0").unwrap();
        peer.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
        let port = peer.local_addr().unwrap().port();
        let mut air = UdpAir::new(UdpAirConfig::default());
        let t = air.add(&UdpUri::new("127.0.0.1", port).unwrap()).unwrap();
        (peer, air, t)
    }

    fn recv(peer: &UdpSocket) -> (Vec<u8>, SocketAddr) {
        let mut buf = [0u8; 64];
        let (n, from) = peer.recv_from(&mut buf).unwrap();
        (buf[..n].to_vec(), from)
    }

    /// Send `bytes` to the air and wait until a call sees them (loopback is fast, but not
    /// synchronous).
    fn deliver(peer: &UdpSocket, to: SocketAddr, bytes: &[u8], air: &mut UdpAir, t: Target) {
        peer.send_to(bytes, to).unwrap();
        for _ in 0..200 {
            let before = air.stats(t.address).unwrap().received;
            let cap = air.config.queue_capacity;
            lock(&air.links)
                .get_mut(&t.address)
                .unwrap()
                .drain(ms(0), cap);
            if air.stats(t.address).unwrap().received > before {
                return;
            }
            std::thread::sleep(ms(5));
        }
        panic!("datagram never arrived");
    }

    fn up(air: &mut UdpAir, t: Target, now: Duration, bytes: &[u8]) -> Option<Frame> {
        air.uplink(now, t.address, t.channel, t.rate, bytes)
    }

    fn probe_bytes(seq: u32) -> Vec<u8> {
        let mut v = vec![0xF0];
        v.extend_from_slice(&PROBE_MAGIC);
        v.extend_from_slice(&seq.to_le_bytes());
        v
    }

    #[test]
    fn silent_vehicle_is_not_acked_and_gets_a_probe() {
        let (peer, mut air, t) = pair();
        assert_eq!(up(&mut air, t, ms(0), &[0xFF, 0x05, 0x01]), None);
        let (probe, _) = recv(&peer);
        assert_eq!(
            probe,
            probe_bytes(0),
            "a link echo with the magic and sequence 0"
        );
        let s = air.stats(t.address).unwrap();
        assert_eq!((s.not_acked, s.probes), (1, 1));
        // An unknown address or the wrong channel is nobody.
        let other = UdpAir::target_for(7).unwrap();
        assert_eq!(up(&mut air, other, ms(0), &[0xFF]), None);
        let wrong = RadioChannel::new(81).unwrap();
        assert_eq!(air.uplink(ms(0), t.address, wrong, t.rate, &[0xFF]), None);
    }

    #[test]
    fn safelink_handshake_downlink_queue_and_dedup() {
        let (peer, mut air, t) = pair();
        up(&mut air, t, ms(0), &[0xFF, 0x05, 0x01]);
        let (probe, from) = recv(&peer);
        // The vehicle echoes the probe: the link is good.
        deliver(&peer, from, &probe, &mut air, t);
        let ack = up(&mut air, t, ms(1), &[0xFF, 0x05, 0x01]).unwrap();
        assert_eq!(ack.as_slice(), &[0xFF, 0x05, 0x01]);
        // Two downlink packets arrive; the host's first packet (up=0, down=0) is new data.
        deliver(&peer, from, &[0x52, 1, 2, 3], &mut air, t);
        deliver(&peer, from, &[0x52, 4, 5, 6], &mut air, t);
        let ack = up(&mut air, t, ms(2), &[0xC1, 9, 9]).unwrap();
        assert_eq!(ack.as_slice(), &[0x52, 1, 2, 3]);
        let (got, _) = recv(&peer);
        assert_eq!(got, vec![0xC1, 9, 9], "link bits cleared, forwarded");
        // The host missed that ack and resends the same bytes: not forwarded again, same ack.
        let ack = up(&mut air, t, ms(3), &[0xC1, 9, 9]).unwrap();
        assert_eq!(ack.as_slice(), &[0x52, 1, 2, 3]);
        assert_eq!(air.stats(t.address).unwrap().duplicates, 1);
        // Next packet (up=1, down=1): the second downlink packet, stamped down=1.
        let ack = up(&mut air, t, ms(4), &[0xF3 | UP_BIT | DOWN_BIT]).unwrap();
        assert_eq!(ack.as_slice(), &[0x52 | DOWN_BIT, 4, 5, 6]);
        // Nothing left: a null, stamped down=0.
        let ack = up(&mut air, t, ms(5), &[0xF3]).unwrap();
        assert_eq!(ack.as_slice(), &[0xF3]);
    }

    #[test]
    fn full_queue_drops_the_oldest_and_silence_ends_the_acks() {
        let (peer, _, _) = pair();
        let port = peer.local_addr().unwrap().port();
        let mut air = UdpAir::new(UdpAirConfig {
            queue_capacity: 2,
            ..UdpAirConfig::default()
        });
        let t = air.add(&UdpUri::new("127.0.0.1", port).unwrap()).unwrap();
        up(&mut air, t, ms(0), &[0xFF]);
        let (probe, from) = recv(&peer);
        deliver(&peer, from, &probe, &mut air, t);
        for k in 1..=3u8 {
            deliver(&peer, from, &[0x52, k], &mut air, t);
        }
        assert_eq!(air.stats(t.address).unwrap().downlink_dropped, 1);
        // Without Safelink every exchange takes the next packet: 2 and 3 (1 was dropped).
        assert_eq!(
            up(&mut air, t, ms(1), &[0xFF]).unwrap().as_slice(),
            &[0x52, 2]
        );
        assert_eq!(
            up(&mut air, t, ms(2), &[0xFF]).unwrap().as_slice(),
            &[0x52, 3]
        );
        // The probe answered at 0 ms keeps the link good; the next, sent at 15 ms and never
        // answered, is lost after the 20 ms timeout, and the link is not acked from then on.
        assert!(up(&mut air, t, ms(15), &[0xFF]).is_some());
        assert!(up(&mut air, t, ms(35), &[0xFF]).is_some());
        assert_eq!(up(&mut air, t, ms(36), &[0xFF]), None);
        let s = air.stats(t.address).unwrap();
        assert_eq!((s.probes, s.probes_answered, s.probes_lost), (3, 1, 1));
        // Duplicate URIs are refused.
        let e = air.add(&UdpUri::new("127.0.0.1", port).unwrap());
        assert!(matches!(e, Err(UdpAirError::Duplicate { .. })), "{e:?}");
    }

    #[test]
    fn polls_stay_local_and_probes_go_every_10_ms_measuring_the_round_trip() {
        let (peer, mut air, t) = pair();
        // 50 ms of polls; the vehicle echoes every other probe (a lossy round trip).
        for k in 0..50u64 {
            up(&mut air, t, ms(k), &[0xFF]);
            if k % 10 == 0 {
                let (probe, from) = recv(&peer);
                assert_eq!(
                    probe,
                    probe_bytes(u32::try_from(k / 10).unwrap()),
                    "no null forwarded"
                );
                if k % 20 == 0 {
                    deliver(&peer, from, &probe, &mut air, t);
                }
            }
        }
        up(&mut air, t, ms(61), &[0xFF]);
        let s = air.stats(t.address).unwrap();
        // Probes at 0, 10, 20, 30, 40 and 61; answered 0, 20, 40; 10 and 30 timed out (61 is
        // still in flight).
        assert_eq!((s.probes, s.probes_answered, s.probes_lost), (6, 3, 2));
        // Polls while the latest resolved probe was lost were not acked.
        assert!(s.not_acked > 0, "{s:?}");
        // The echo answers were not queued as downlink.
        assert!(lock(&air.links).get(&t.address).unwrap().queue.is_empty());
        assert_eq!(s.received, 3);
    }

    fn local(port: u16) -> UdpUri {
        UdpUri::new("127.0.0.1", port).unwrap()
    }

    #[tokio::test]
    async fn a_handle_adds_and_removes_links_of_the_running_air() {
        let mut air = UdpAir::new(UdpAirConfig::default());
        let h = air.handle();
        let a = air.add(&local(40001)).unwrap();
        assert_eq!(Some(a), UdpAir::target_for(0));
        // The handle shares the table: its links are the air's.
        let b = h.add(&local(40002)).await.unwrap();
        assert_eq!(Some(b), UdpAir::target_for(1));
        assert_eq!((air.len(), h.len()), (2, 2));
        assert_eq!(h.target_of(&local(40002)), Some(b));
        assert!(air.peer(b.address).is_some());
        // Duplicates are refused, through either side.
        let e = h.add(&local(40001)).await;
        assert!(matches!(e, Err(UdpAirError::Duplicate { .. })), "{e:?}");
        let e = air.add(&local(40002));
        assert!(matches!(e, Err(UdpAirError::Duplicate { .. })), "{e:?}");
        // Removing frees the URI and the target: the air no longer answers at it, and the next
        // add takes the lowest free target again.
        assert_eq!(h.remove(&local(40001)), Some(a));
        assert_eq!(h.remove(&local(40001)), None);
        assert_eq!(h.target_of(&local(40001)), None);
        assert_eq!(up(&mut air, a, ms(0), &[0xFF]), None);
        assert_eq!(air.stats(a.address), None);
        assert_eq!(h.add(&local(40003)).await.unwrap(), a);
        assert_eq!(
            h.add(&local(40001)).await.unwrap(),
            UdpAir::target_for(2).unwrap()
        );
        assert_eq!(air.len(), 3);
        assert!(!h.is_empty());
    }

    #[tokio::test]
    async fn the_table_is_capped_and_a_bad_host_is_a_typed_error() {
        let mut air = UdpAir::new(UdpAirConfig {
            max_links: 2,
            ..UdpAirConfig::default()
        });
        let h = air.handle();
        air.add(&local(40011)).unwrap();
        h.add(&local(40012)).await.unwrap();
        let e = h.add(&local(40013)).await;
        assert!(matches!(e, Err(UdpAirError::Full { max: 2 })), "{e:?}");
        let e = air.add(&local(40013)).unwrap_err();
        assert_eq!(e.to_string(), "at most 2 udp:// Crazyflies");
        h.remove(&local(40011)).unwrap();
        h.add(&local(40013)).await.unwrap();
        // The cap never exceeds what the synthetic addresses allow.
        let big = UdpAir::new(UdpAirConfig {
            max_links: 10_000,
            ..UdpAirConfig::default()
        });
        let e = insert_link(
            &big.links,
            10_000,
            &local(1),
            "127.0.0.1:1".parse().unwrap(),
        );
        assert!(e.is_ok());
        lock(&big.links).clear();
        for k in 0..MAX_UDP_CRAZYFLIES {
            let p = u16::try_from(k + 1).unwrap();
            insert_link(
                &big.links,
                10_000,
                &local(p),
                "127.0.0.1:1".parse().unwrap(),
            )
            .unwrap();
        }
        let e = big.handle().add(&local(60000)).await;
        assert!(
            matches!(
                e,
                Err(UdpAirError::Full {
                    max: MAX_UDP_CRAZYFLIES
                })
            ),
            "{e:?}"
        );
        // A host that does not resolve: an error naming the URI, and no link.
        let bad = UdpUri::new("no-such-host.invalid", 19850).unwrap();
        let e = h.add(&bad).await.unwrap_err();
        assert!(
            matches!(
                e,
                UdpAirError::Resolve { .. } | UdpAirError::NoAddress { .. }
            ),
            "{e:?}"
        );
        assert!(
            e.to_string()
                .starts_with("udp://no-such-host.invalid:19850"),
            "{e}"
        );
        assert_eq!(h.len(), 2);
    }

    #[tokio::test]
    async fn a_sim_radio_over_the_air_connects_a_safelink() {
        // The scheduler's view: the radio's exchange and crtp's Safelink against a vehicle
        // thread that answers every datagram the way cfsim does.
        let peer = UdpSocket::bind("127.0.0.1:0").unwrap();
        let port = peer.local_addr().unwrap().port();
        peer.set_read_timeout(Some(ms(3000))).unwrap();
        let vehicle = std::thread::spawn(move || {
            let mut buf = [0u8; 64];
            let mut echoed = 0;
            while let Ok((n, from)) = peer.recv_from(&mut buf) {
                if buf[0] & 0xF3 == 0xF3 {
                    peer.send_to(&[0xF3], from).unwrap();
                } else {
                    // Link echo (port 15 ch 0): answer with the same bytes, the air's probes
                    // included.
                    assert_eq!(buf[0], 0xF0, "link bits must be cleared");
                    peer.send_to(&buf[..n], from).unwrap();
                    if buf.get(1..4) != Some(&PROBE_MAGIC[..]) {
                        echoed += 1;
                        if echoed == 1 {
                            return echoed;
                        }
                    }
                }
            }
            echoed
        });
        let mut air = UdpAir::new(UdpAirConfig::default());
        let t = air.add(&UdpUri::new("127.0.0.1", port).unwrap()).unwrap();
        let mut radio = SimRadio::new(
            SimRadioConfig {
                dongle: UdpAir::dongle(),
                timing: UdpAir::timing(),
                ..SimRadioConfig::default()
            },
            Box::new(air),
        );
        assert!(!radio.info().capabilities.broadcast);
        let t0 = tokio::time::Instant::now();
        let now = || crtp::safelink::Timestamp::from_micros(t0.elapsed().as_micros() as u64);
        let mut link = crtp::safelink::Safelink::new(Default::default(), now());
        link.send(&[0xF0, 1, 2, 3]).unwrap();
        let mut echo = None;
        for _ in 0..2000 {
            let tx = link.poll_transmit().unwrap();
            let reply = radio.exchange(t, &tx.bytes).await.unwrap();
            if let Some(p) = link.handle_ack(now(), &reply.to_link_ack()) {
                echo = Some(p);
                break;
            }
            tokio::time::sleep(ms(1)).await;
        }
        assert_eq!(link.state(), crtp::safelink::LinkState::Connected);
        assert_eq!(echo.unwrap().as_slice(), &[0xF0, 1, 2, 3]);
        assert_eq!(vehicle.join().unwrap(), 1);
    }
}
