//! Computation packets across hosts (feature `federation`; `docs/federation.md`,
//! "Computation across hosts").
//!
//! ```text
//!  sending host:  network task ─ link model ─▶ Bridge::send ─▶ put radiod/<lab>/net/agent/<n>/in
//!                                                              (NetPacket, congestion control drop)
//!  owning host:   subscriber on its agents' keys ─▶ NetworkHandle::deliver_remote (bounded)
//!                 ─▶ network task ─▶ the vehicle's scheduler (send_only, no second model)
//! ```
//!
//! Every host is given the same graph (`[federation] agents` and `[network]`); an agent that
//! no local Crazyflie has is another host's. The key is per destination agent, so the sender
//! needs no map of who owns what: Zenoh takes the packet to whoever subscribes. Who owns an
//! agent is known from Zenoh's matching status of the agent's publisher: with no subscriber
//! (its host vanished, or none ever had it) a copy is refused with [`RemoteDrop::NoOwner`],
//! which the network counts as unreachable on its edge; when the host comes back, its new
//! subscriber matches and the edge carries again.
//!
//! # Queues and what happens when they are full
//! - Out: Zenoh's bounded transmission queue, congestion control `Drop`, so the network task
//!   never waits on a slow host; what Zenoh drops there is not seen here (it is lost like a
//!   packet on a lossy link). A refused `put` is counted ([`NetStats::put_errors`]) and the
//!   copy counted unreachable.
//! - Out, before Zenoh: a bounded queue ([`OUT_CAPACITY`]) to one publishing thread, so the
//!   network task never calls Zenoh; full: the copy is refused, counted in
//!   [`NetStats::put_errors`] and unreachable on its edge.
//! - Publishers: one per remote agent of `[federation] agents`, at most 256 (agents are `u8`).
//! - In: no queue of ours before the network's: Zenoh's callback checks the packet and
//!   `try_send`s it into the network's bounded remote queue; full: dropped and counted
//!   (`NetworkStats::remote_input_dropped`).

use std::collections::{BTreeMap, BTreeSet};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use crtp::header::{Header, Port};
use prost::Message;
use radiod_api::v1 as pb;
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::qos::CongestionControl;
use zenoh::sample::{Locality, Sample};
use zenoh::{Session, Wait};

use super::keys::Keys;
use super::FederationError;
use crate::network::{NetworkHandle, RemoteDrop, RemoteSink};
use crate::record::event::WallTime;

/// Counters of the cross-host computation traffic.
#[derive(Debug, Default)]
pub struct NetStats {
    /// Copies published to another host.
    pub published: AtomicU64,
    /// Puts (or publisher declarations) Zenoh refused.
    pub put_errors: AtomicU64,
    /// Copies received for a local agent and handed to the network.
    pub received: AtomicU64,
    /// Samples that were not a good `NetPacket` for the key's agent (dropped).
    pub bad_packets: AtomicU64,
}

/// The sending side: the network's [`RemoteSink`]. It never calls Zenoh itself (the network
/// task must not wait on it): a copy goes into a bounded queue to one publishing thread, and
/// whether an agent's host is there is a flag that Zenoh's matching listener keeps.
pub struct Bridge {
    /// Per remote agent: some host subscribes to its key.
    owned: BTreeMap<u8, Arc<AtomicBool>>,
    out: std::sync::mpsc::SyncSender<(u8, Vec<u8>)>,
    me: String,
    stats: Arc<NetStats>,
}

impl std::fmt::Debug for Bridge {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Bridge")
            .field("host", &self.me)
            .field("remote_agents", &self.owned.keys().collect::<Vec<_>>())
            .finish_non_exhaustive()
    }
}

/// Copies waiting for the publishing thread; full: the copy is refused (counted unreachable
/// on its edge, and in [`NetStats::put_errors`]).
pub const OUT_CAPACITY: usize = 1024;

impl RemoteSink for Bridge {
    fn send(&self, src: u8, dst: u8, frame: &[u8], sent_at: WallTime) -> Result<(), RemoteDrop> {
        if !self
            .owned
            .get(&dst)
            .is_some_and(|o| o.load(Ordering::Relaxed))
        {
            return Err(RemoteDrop::NoOwner);
        }
        let channel = frame
            .first()
            .map_or(0, |&h| Header::from_byte(h).channel.get());
        let packet = pb::NetPacket {
            source_agent: src.into(),
            destination_agent: dst.into(),
            channel: channel.into(),
            packet: frame.to_vec(),
            sent_at: Some(timestamp(sent_at)),
            host: self.me.clone(),
        };
        match self.out.try_send((dst, packet.encode_to_vec())) {
            Ok(()) => Ok(()),
            Err(_) => {
                self.stats.put_errors.fetch_add(1, Ordering::Relaxed);
                Err(RemoteDrop::Refused)
            }
        }
    }

    fn reachable(&self, agent: u8) -> bool {
        self.owned
            .get(&agent)
            .is_some_and(|o| o.load(Ordering::Relaxed))
    }
}

/// The publishing thread: one publisher per remote agent, congestion control drop.
fn publish(
    publishers: BTreeMap<u8, Publisher<'static>>,
    rx: std::sync::mpsc::Receiver<(u8, Vec<u8>)>,
    stats: Arc<NetStats>,
) {
    // Ends when the bridge (the sender) is dropped with the network.
    while let Ok((dst, bytes)) = rx.recv() {
        let ok = publishers
            .get(&dst)
            .is_some_and(|p| p.put(bytes).wait().is_ok());
        let c = if ok {
            &stats.published
        } else {
            &stats.put_errors
        };
        c.fetch_add(1, Ordering::Relaxed);
    }
}

fn timestamp(t: WallTime) -> prost_types::Timestamp {
    let ns = t.unix_ns;
    prost_types::Timestamp {
        seconds: i64::try_from(ns / 1_000_000_000).unwrap_or(i64::MAX),
        nanos: i32::try_from(ns % 1_000_000_000).unwrap_or(0),
    }
}

fn wall(t: Option<&prost_types::Timestamp>) -> WallTime {
    match t {
        Some(t) if t.seconds >= 0 && t.nanos >= 0 => WallTime::from_unix_ns(
            u64::try_from(t.seconds)
                .unwrap_or(0)
                .saturating_mul(1_000_000_000)
                .saturating_add(u64::try_from(t.nanos).unwrap_or(0)),
        ),
        // No time (or one before 1970): count it as sent now, with no latency.
        _ => WallTime::from_unix_ns(
            u64::try_from(
                SystemTime::now()
                    .duration_since(UNIX_EPOCH)
                    .unwrap_or(Duration::ZERO)
                    .as_nanos(),
            )
            .unwrap_or(u64::MAX),
        ),
    }
}

/// Why a received sample is not a packet for `agent`.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum BadPacket {
    #[error("not a radiod.v1.NetPacket: {0}")]
    Decode(String),
    #[error("for agent {got}, on agent {key}'s key")]
    OtherAgent { got: u32, key: u8 },
    #[error("source agent {0} is not an agent number")]
    Source(u32),
    #[error("a computation packet is 2 to 32 bytes, got {0}")]
    Length(usize),
    #[error("not a port 11 channel 1 or 3 packet")]
    NotComputation,
}

/// A received `NetPacket` for agent `key_agent`, checked: its source, and the frame to give
/// the vehicle (pure, for the tests).
pub fn check_packet(bytes: &[u8], key_agent: u8) -> Result<(u8, pb::NetPacket), BadPacket> {
    let p = pb::NetPacket::decode(bytes).map_err(|e| BadPacket::Decode(e.to_string()))?;
    if p.destination_agent != u32::from(key_agent) {
        return Err(BadPacket::OtherAgent {
            got: p.destination_agent,
            key: key_agent,
        });
    }
    let src = u8::try_from(p.source_agent).map_err(|_| BadPacket::Source(p.source_agent))?;
    if !(2..=crtp::MAX_PACKET).contains(&p.packet.len()) {
        return Err(BadPacket::Length(p.packet.len()));
    }
    let h = p.packet.first().map(|&b| Header::from_byte(b));
    if !h.is_some_and(|h| h.port == Port::COMPUTATION && matches!(h.channel.get(), 1 | 3)) {
        return Err(BadPacket::NotComputation);
    }
    Ok((src, p))
}

/// The cross-host computation traffic of one host: the [`Bridge`] installed in the network,
/// and the subscribers for its own agents, one per agent (at most 256: agents are `u8`),
/// kept in step with the fleet by [`Net::follow`]. Dropping it ends the subscriptions.
pub struct Net {
    pub stats: Arc<NetStats>,
    session: Session,
    keys: Keys,
    network: NetworkHandle,
    subscribers: BTreeMap<u8, Subscriber<()>>,
}

impl std::fmt::Debug for Net {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Net")
            .field("agents", &self.subscribers.keys().collect::<Vec<_>>())
            .finish_non_exhaustive()
    }
}

impl Net {
    /// The agents whose packets this host takes from the lab now.
    pub fn agents(&self) -> Vec<u8> {
        self.subscribers.keys().copied().collect()
    }

    /// Subscribes to the key of every agent of `agents` not subscribed yet, and ends the
    /// subscription of every other (the fleet's agents now: a Crazyflie added or removed at
    /// run time). An agent whose subscriber goes is unreachable for the other hosts at once
    /// (their publisher's matching status); one that comes is reachable as soon as Zenoh
    /// tells them. A declaration Zenoh refuses is logged and counted, and tried again at the
    /// next change of the fleet.
    pub async fn follow(&mut self, agents: &BTreeSet<u8>) {
        let (gone, new) = changes(&self.subscribers.keys().copied().collect(), agents);
        for agent in &gone {
            // Dropping a subscriber undeclares it.
            self.subscribers.remove(agent);
        }
        let mut added = Vec::new();
        for agent in new {
            let (net, st) = (self.network.clone(), self.stats.clone());
            let sub = self
                .session
                .declare_subscriber(self.keys.net_in(agent))
                .allowed_origin(Locality::Remote)
                .callback(move |s: Sample| on_packet(&net, &st, agent, &s))
                .await;
            match sub {
                Ok(sub) => {
                    self.subscribers.insert(agent, sub);
                    added.push(agent);
                }
                Err(e) => {
                    self.stats.put_errors.fetch_add(1, Ordering::Relaxed);
                    tracing::error!(
                        agent,
                        "federation: cannot take agent {agent}'s computation packets from the \
                         lab: {e}"
                    );
                }
            }
        }
        if !added.is_empty() || !gone.is_empty() {
            tracing::info!(
                ?added, ?gone, agents = ?self.agents(),
                "federation: computation packets for this host's agents are taken from the lab"
            );
        }
    }
}

/// What [`Net::follow`] changes: the agents to unsubscribe and those to subscribe.
fn changes(now: &BTreeSet<u8>, want: &BTreeSet<u8>) -> (Vec<u8>, Vec<u8>) {
    (
        now.difference(want).copied().collect(),
        want.difference(now).copied().collect(),
    )
}

/// Declares a publisher for each of `remote_agents` (the lab's agents no local Crazyflie
/// has), installs the bridge in `network`, and subscribes to `local_agents`' keys (the agents
/// of this host's Crazyflies at start; [`Net::follow`] keeps them in step with the fleet).
pub async fn start(
    session: &Session,
    keys: &Keys,
    me: &str,
    network: &NetworkHandle,
    local_agents: &[u8],
    remote_agents: &[u8],
) -> Result<Net, FederationError> {
    let stats = Arc::new(NetStats::default());
    let declare = |what: String| {
        move |e: zenoh::Error| FederationError::Declare {
            what,
            message: e.to_string(),
        }
    };
    let mut publishers = BTreeMap::new();
    let mut owned = BTreeMap::new();
    for &agent in remote_agents {
        let p = session
            .declare_publisher(keys.net_in(agent))
            .congestion_control(CongestionControl::Drop)
            .allowed_destination(Locality::Remote)
            .await
            .map_err(declare(format!(
                "the computation publisher of agent {agent}"
            )))?;
        let now = p.matching_status().await.is_ok_and(|s| s.matching());
        let flag = Arc::new(AtomicBool::new(now));
        let f = flag.clone();
        p.matching_listener()
            .callback(move |s| f.store(s.matching(), Ordering::Relaxed))
            .background()
            .await
            .map_err(declare(format!("the matching listener of agent {agent}")))?;
        publishers.insert(agent, p);
        owned.insert(agent, flag);
    }
    let (out, rx) = std::sync::mpsc::sync_channel(OUT_CAPACITY);
    let st = stats.clone();
    std::thread::Builder::new()
        .name("radiod-fed-net".to_owned())
        .spawn(move || publish(publishers, rx, st))
        .map_err(|e| FederationError::Declare {
            what: "the computation publishing thread".to_owned(),
            message: e.to_string(),
        })?;
    let bridge = Arc::new(Bridge {
        owned,
        out,
        me: me.to_owned(),
        stats: stats.clone(),
    });
    network
        .set_remote(bridge)
        .await
        .map_err(|e| FederationError::Declare {
            what: "the computation bridge".to_owned(),
            message: e.to_string(),
        })?;
    let mut net = Net {
        stats,
        session: session.clone(),
        keys: keys.clone(),
        network: network.clone(),
        subscribers: BTreeMap::new(),
    };
    net.follow(&local_agents.iter().copied().collect()).await;
    if net.subscribers.len() < local_agents.len() {
        return Err(FederationError::Declare {
            what: "the computation subscribers of this host's agents".to_owned(),
            message: "Zenoh refused some (logged above)".to_owned(),
        });
    }
    Ok(net)
}

fn on_packet(net: &NetworkHandle, stats: &NetStats, agent: u8, s: &Sample) {
    match check_packet(&s.payload().to_bytes(), agent) {
        Ok((src, p)) => {
            // A full queue is counted by the network (remote_input_dropped).
            let _ = net.deliver_remote(src, agent, &p.packet, wall(p.sent_at.as_ref()));
            stats.received.fetch_add(1, Ordering::Relaxed);
        }
        Err(e) => {
            tracing::debug!(key = %s.key_expr(), "federation: a computation packet refused: {e}");
            stats.bad_packets.fetch_add(1, Ordering::Relaxed);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn packet(dst: u32, frame: Vec<u8>) -> Vec<u8> {
        pb::NetPacket {
            source_agent: 2,
            destination_agent: dst,
            channel: 1,
            packet: frame,
            sent_at: Some(timestamp(WallTime::from_unix_ns(1_500_000_000))),
            host: "a".into(),
        }
        .encode_to_vec()
    }

    fn header(channel: u8) -> u8 {
        // Port 11 in the high nibble, the channel in the low two bits.
        (11 << 4) | channel
    }

    #[test]
    fn following_the_fleet_subscribes_new_agents_and_ends_the_gone_ones() {
        let set = |v: &[u8]| v.iter().copied().collect::<BTreeSet<u8>>();
        // A Crazyflie with agent 7 added, the one with agent 2 removed.
        assert_eq!(changes(&set(&[2, 3]), &set(&[3, 7])), (vec![2], vec![7]));
        assert_eq!(changes(&set(&[3]), &set(&[3])), (vec![], vec![]));
        assert_eq!(changes(&set(&[]), &set(&[0, 255])), (vec![], vec![0, 255]));
        assert_eq!(changes(&set(&[0, 1]), &set(&[])), (vec![0, 1], vec![]));
    }

    #[test]
    fn a_good_packet_passes_and_bad_ones_get_their_reason() {
        let (src, p) = check_packet(&packet(3, vec![header(1), 2, 0, 0]), 3).unwrap();
        assert_eq!((src, p.packet.len()), (2, 4));
        assert_eq!(
            wall(p.sent_at.as_ref()),
            WallTime::from_unix_ns(1_500_000_000)
        );
        assert!(check_packet(&packet(3, vec![header(3), 1]), 3).is_ok());
        assert_eq!(
            check_packet(&packet(4, vec![header(1), 2]), 3),
            Err(BadPacket::OtherAgent { got: 4, key: 3 })
        );
        assert_eq!(
            check_packet(&packet(3, vec![header(1)]), 3),
            Err(BadPacket::Length(1))
        );
        assert_eq!(
            check_packet(&packet(3, vec![header(1); 33]), 3),
            Err(BadPacket::Length(33))
        );
        assert_eq!(
            check_packet(&packet(3, vec![header(2), 0]), 3),
            Err(BadPacket::NotComputation)
        );
        assert_eq!(
            check_packet(&packet(3, vec![0x30, 0]), 3),
            Err(BadPacket::NotComputation)
        );
        let mut big_src = pb::NetPacket::decode(&*packet(3, vec![header(1), 0])).unwrap();
        big_src.source_agent = 300;
        assert_eq!(
            check_packet(&big_src.encode_to_vec(), 3),
            Err(BadPacket::Source(300))
        );
        assert!(matches!(
            check_packet(&[0xff, 0xff, 0xff], 3),
            Err(BadPacket::Decode(_))
        ));
    }
}
