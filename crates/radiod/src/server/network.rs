//! `radiod.v1.Network`: the emulated agent-to-agent network (netemu inside radiod).
//!
//! The API names nodes by Crazyflie name; the router knows agent numbers. The map between them
//! is each Crazyflie's `agent` in the fleet; another federated host's agent `n` (one of
//! `[federation] agents` that no local Crazyflie has) is named by its Crazyflie when that
//! host's published state gives the agent (`CfState.agent`), else `agent<n>`; both names are
//! taken, so a graph read from one host can be set on another (docs/federation.md,
//! "Computation across hosts"). Link models translate as follows: `loss` and
//! `burst` map to netemu's independent and Gilbert–Elliott loss (one of them per edge; both at
//! once is INVALID_ARGUMENT), `bandwidth_bps` to a byte token bucket over 32-byte frames whose
//! backlog is `queue_packets` frames, and jitter may reorder (as the proto says).

use std::collections::{BTreeMap, BTreeSet};
use std::time::{Duration, SystemTime};

use radiod_api::v1 as pb;
use radiod_api::v1::network_server::Network;
use tonic::{Request, Response, Status};

use super::fleet::{duration, timestamp};
use super::Api;
use crate::network::{EdgeSpec, GraphSnapshot, GraphSpec, NetworkError, PartitionSpec};

/// The longest delay or jitter a link may have.
pub const MAX_DELAY: Duration = Duration::from_secs(10);
/// Bytes a CRTP frame costs on an emulated link.
pub const FRAME_BYTES: u64 = 32;

#[derive(Debug, Clone)]
pub struct NetworkService {
    api: Api,
}

impl NetworkService {
    pub fn new(api: Api) -> NetworkService {
        NetworkService { api }
    }
}

/// Crazyflie name ↔ agent number, from the fleet as it is now; and the agents of other
/// federated hosts, by their Crazyflie's name when its host publishes the agent in its state
/// (`CfState.agent`), else as `agent<n>` (both names are taken).
struct Agents {
    by_name: BTreeMap<String, u8>,
    by_agent: BTreeMap<u8, String>,
    /// `[federation] agents` that no local Crazyflie has: other hosts' (docs/federation.md,
    /// "Computation across hosts").
    remote: BTreeSet<u8>,
    /// Other hosts' Crazyflies: name → (host, the agent its last state gave, if any).
    remote_cfs: BTreeMap<String, (String, Option<u8>)>,
    /// The remote agents named by a Crazyflie (the first by name when two claim one).
    remote_by_agent: BTreeMap<u8, String>,
}

/// One remote Crazyflie for [`Agents`]: its name, host, and published agent.
struct RemoteAgent {
    name: String,
    host: String,
    agent: Option<u32>,
}

impl Agents {
    fn of(api: &Api) -> Agents {
        let fleet = api.daemon.fleet();
        let mut local = Vec::new();
        for n in fleet.names() {
            if let Some(a) = fleet.crazyflie_config(&n).ok().and_then(|c| c.agent) {
                local.push((n, a));
            }
        }
        let remotes: Vec<RemoteAgent> = api
            .federation
            .get()
            .map(|f| {
                f.view()
                    .remotes(f.now())
                    .into_iter()
                    .map(|r| RemoteAgent {
                        agent: r.state.as_ref().and_then(|s| s.agent),
                        name: r.name,
                        host: r.host,
                    })
                    .collect()
            })
            .unwrap_or_default();
        Agents::new(local, &api.daemon.config().network_agents(), remotes)
    }

    /// From this host's `(name, agent)`s, the network's agents (the lab's under
    /// federation) and the other hosts' Crazyflies (pure, for the tests).
    fn new(local: Vec<(String, u8)>, network: &[u8], remotes: Vec<RemoteAgent>) -> Agents {
        let mut by_name = BTreeMap::new();
        let mut by_agent = BTreeMap::new();
        for (n, a) in local {
            by_agent.insert(a, n.clone());
            by_name.insert(n, a);
        }
        let remote: BTreeSet<u8> = network
            .iter()
            .copied()
            .filter(|a| !by_agent.contains_key(a))
            .collect();
        let mut remote_cfs = BTreeMap::new();
        let mut remote_by_agent = BTreeMap::new();
        for r in remotes {
            if by_name.contains_key(&r.name) {
                continue;
            }
            // An agent number beyond u8 is no agent of any network.
            let agent = r.agent.and_then(|a| u8::try_from(a).ok());
            if let Some(a) = agent.filter(|a| remote.contains(a)) {
                remote_by_agent.entry(a).or_insert_with(|| r.name.clone());
            }
            remote_cfs.insert(r.name, (r.host, agent));
        }
        Agents {
            by_name,
            by_agent,
            remote,
            remote_cfs,
            remote_by_agent,
        }
    }

    fn agent(&self, name: &str, field: &str) -> Result<u8, Status> {
        if name.is_empty() {
            return Err(Status::invalid_argument(format!(
                "{field}: a name is required"
            )));
        }
        if let Some(&a) = self.by_name.get(name) {
            return Ok(a);
        }
        if let Some((host, agent)) = self.remote_cfs.get(name) {
            return match agent {
                Some(a) if self.remote.contains(a) => Ok(*a),
                Some(a) => Err(Status::not_found(format!(
                    "{field}: {name:?} is radiod host {host:?}'s agent {a}, which is not one of \
                     this host's `[federation] agents` (give every host the same list)"
                ))),
                None => Err(Status::not_found(format!(
                    "{field}: {name:?} is radiod host {host:?}'s and has no agent number (or \
                     its host's state has not said it yet): it is no agent of the network"
                ))),
            };
        }
        match remote_agent(name) {
            Some(a) if self.remote.contains(&a) => Ok(a),
            _ => Err(Status::not_found(format!(
                "{field}: {name:?} is not an agent of the network (no such Crazyflie on any \
                 host, or it has no `agent`; another host's agent n is also `agent<n>`, n in \
                 `[federation] agents`)"
            ))),
        }
    }

    fn name(&self, agent: u8) -> String {
        self.by_agent
            .get(&agent)
            .or_else(|| self.remote_by_agent.get(&agent))
            .cloned()
            .unwrap_or_else(|| format!("agent{agent}"))
    }

    /// [`Self::name`] for a netemu id (a partition's member).
    fn name_of_id(&self, agent: netemu::AgentId) -> String {
        match u8::try_from(agent.0) {
            Ok(a) => self.name(a),
            Err(_) => format!("agent{agent}"),
        }
    }
}

/// `n` of a name `agent<n>` (decimal, no sign or leading zero: one name per agent).
fn remote_agent(name: &str) -> Option<u8> {
    let n = name.strip_prefix("agent")?;
    let canonical =
        !n.is_empty() && n.bytes().all(|b| b.is_ascii_digit()) && (n == "0" || !n.starts_with('0'));
    n.parse().ok().filter(|_| canonical)
}

fn probability(v: f64, field: &str) -> Result<f64, Status> {
    if v.is_finite() && (0.0..=1.0).contains(&v) {
        Ok(v)
    } else {
        Err(Status::invalid_argument(format!(
            "{field} must be a probability in [0, 1], got {v}"
        )))
    }
}

fn delay(d: Option<&prost_types::Duration>, field: &str) -> Result<Duration, Status> {
    let Some(d) = d else {
        return Ok(Duration::ZERO);
    };
    let d = super::convert::duration(d, field)?;
    if d > MAX_DELAY {
        return Err(Status::invalid_argument(format!(
            "{field} {d:?} is over the 10 s limit"
        )));
    }
    Ok(d)
}

/// The proto's link model as netemu's (`None`: a perfect link).
pub fn model_from_pb(m: Option<&pb::LinkModel>) -> Result<Option<netemu::LinkModel>, Status> {
    let Some(m) = m else {
        return Ok(None);
    };
    let loss = probability(m.loss, "model.loss")?;
    let burst = m
        .burst
        .as_ref()
        .map(|b| -> Result<netemu::GilbertElliott, Status> {
            Ok(netemu::GilbertElliott {
                p_good_to_bad: probability(b.p_good_to_bad, "model.burst.p_good_to_bad")?,
                p_bad_to_good: probability(b.p_bad_to_good, "model.burst.p_bad_to_good")?,
                loss_good: probability(b.loss_good, "model.burst.loss_good")?,
                loss_bad: probability(b.loss_bad, "model.burst.loss_bad")?,
            })
        })
        .transpose()?;
    let loss = match (loss > 0.0, burst) {
        (true, Some(_)) => {
            return Err(Status::invalid_argument(
                "model: give either loss or burst on one edge (put independent loss in \
                 burst.loss_good)",
            ))
        }
        (true, None) => netemu::Loss::Bernoulli(loss),
        (false, Some(b)) => netemu::Loss::GilbertElliott(b),
        (false, None) => netemu::Loss::None,
    };
    let bandwidth = (m.bandwidth_bps > 0).then(|| {
        let bytes_per_s = (m.bandwidth_bps / 8).max(1);
        let queue = u64::from(if m.queue_packets == 0 {
            16
        } else {
            m.queue_packets
        });
        let backlog_ns = (queue * FRAME_BYTES).saturating_mul(1_000_000_000) / bytes_per_s;
        netemu::Bandwidth {
            unit: netemu::RateUnit::Bytes,
            rate: bytes_per_s,
            burst: FRAME_BYTES,
            max_backlog: Duration::from_nanos(backlog_ns),
        }
    });
    Ok(Some(netemu::LinkModel {
        delay: delay(m.delay.as_ref(), "model.delay")?,
        jitter: delay(m.jitter.as_ref(), "model.jitter")?,
        reorder: true,
        loss,
        duplicate: probability(m.duplicate, "model.duplicate")?,
        bandwidth,
    }))
}

fn model_to_pb(m: &netemu::LinkModel) -> pb::LinkModel {
    let (loss, burst) = match m.loss {
        netemu::Loss::None => (0.0, None),
        netemu::Loss::Bernoulli(p) => (p, None),
        netemu::Loss::GilbertElliott(g) => (
            0.0,
            Some(pb::GilbertElliott {
                p_good_to_bad: g.p_good_to_bad,
                p_bad_to_good: g.p_bad_to_good,
                loss_good: g.loss_good,
                loss_bad: g.loss_bad,
            }),
        ),
    };
    let (bandwidth_bps, queue_packets) = match m.bandwidth {
        Some(b) if b.unit == netemu::RateUnit::Bytes => {
            let queue = u128::from(b.rate) * b.max_backlog.as_nanos()
                / 1_000_000_000
                / u128::from(FRAME_BYTES);
            (b.rate * 8, u32::try_from(queue).unwrap_or(u32::MAX))
        }
        Some(b) => (b.rate * FRAME_BYTES * 8, 0),
        None => (0, 0),
    };
    pb::LinkModel {
        delay: Some(duration(m.delay)),
        jitter: Some(duration(m.jitter)),
        loss,
        burst,
        duplicate: m.duplicate,
        bandwidth_bps,
        queue_packets,
    }
}

fn graph_to_pb(g: &GraphSnapshot, agents: &Agents) -> pb::Graph {
    pb::Graph {
        edges: g
            .edges
            .iter()
            .map(|e| pb::Edge {
                src: agents.name(e.src),
                dst: agents.name(e.dst),
                model: e.model.as_ref().map(model_to_pb),
            })
            .collect(),
        partitions: g
            .partitions
            .iter()
            .map(|p| pb::Partition {
                label: String::new(),
                start_after: Some(duration(p.start_after)),
                duration: Some(duration(p.duration)),
                members: p.agents.iter().map(|a| agents.name_of_id(*a)).collect(),
            })
            .collect(),
        seed: g.seed,
    }
}

fn edge_from_pb(e: &pb::Edge, agents: &Agents) -> Result<EdgeSpec, Status> {
    let src = agents.agent(&e.src, "edge.src")?;
    let dst = agents.agent(&e.dst, "edge.dst")?;
    if src == dst {
        return Err(Status::invalid_argument(format!(
            "edge {} -> {}: an agent does not send to itself",
            e.src, e.dst
        )));
    }
    Ok(EdgeSpec {
        src,
        dst,
        model: model_from_pb(e.model.as_ref())?,
    })
}

fn network_status(e: NetworkError) -> Status {
    match e {
        NetworkError::UnknownAgent(_) | NetworkError::UnknownEdge { .. } => {
            Status::not_found(e.to_string())
        }
        NetworkError::Closed => Status::unavailable(e.to_string()),
        _ => Status::invalid_argument(e.to_string()),
    }
}

#[tonic::async_trait]
impl Network for NetworkService {
    async fn get_graph(
        &self,
        _request: Request<pb::GetGraphRequest>,
    ) -> Result<Response<pb::GetGraphResponse>, Status> {
        let net = self.api.daemon.network();
        let g = net.graph().await.map_err(network_status)?;
        let now = net.stats().await.map_err(network_status)?.at;
        let agents = Agents::of(&self.api);
        Ok(Response::new(pb::GetGraphResponse {
            graph: Some(graph_to_pb(&g, &agents)),
            install_time: Some(timestamp(network_wall(g.installed_at, now))),
        }))
    }

    async fn set_graph(
        &self,
        request: Request<pb::SetGraphRequest>,
    ) -> Result<Response<pb::SetGraphResponse>, Status> {
        let graph = request
            .into_inner()
            .graph
            .ok_or_else(|| Status::invalid_argument("graph is required"))?;
        if graph.seed != 0 {
            // netemu's seed is fixed when the router is built (the run's seed).
            tracing::info!(
                seed = graph.seed,
                "SetGraph's seed is ignored: the router keeps the run's seed"
            );
        }
        let agents = Agents::of(&self.api);
        let mut seen = BTreeSet::new();
        let mut edges = Vec::with_capacity(graph.edges.len());
        for e in &graph.edges {
            let spec = edge_from_pb(e, &agents)?;
            if !seen.insert((spec.src, spec.dst)) {
                return Err(Status::invalid_argument(format!(
                    "edge {} -> {} is given twice",
                    e.src, e.dst
                )));
            }
            edges.push(spec);
        }
        let mut partitions = Vec::with_capacity(graph.partitions.len());
        for (i, p) in graph.partitions.iter().enumerate() {
            if p.members.is_empty() {
                return Err(Status::invalid_argument(format!(
                    "partitions[{i}].members is empty"
                )));
            }
            let members = p
                .members
                .iter()
                .map(|m| agents.agent(m, &format!("partitions[{i}].members")))
                .map(|a| a.map(|a| netemu::AgentId(a.into())))
                .collect::<Result<BTreeSet<_>, Status>>()?;
            let length = delay(p.duration.as_ref(), &format!("partitions[{i}].duration"))?;
            if length.is_zero() {
                return Err(Status::invalid_argument(format!(
                    "partitions[{i}].duration must be greater than 0"
                )));
            }
            partitions.push(PartitionSpec {
                agents: members,
                start_after: delay(
                    p.start_after.as_ref(),
                    &format!("partitions[{i}].start_after"),
                )?,
                duration: length,
            });
        }
        let g = self
            .api
            .daemon
            .network()
            .set_graph(GraphSpec { edges, partitions })
            .await
            .map_err(network_status)?;
        // "Statistics restart."
        let _ = self.api.daemon.network().reset_stats().await;
        Ok(Response::new(pb::SetGraphResponse {
            graph: Some(graph_to_pb(&g, &agents)),
        }))
    }

    async fn set_edge(
        &self,
        request: Request<pb::SetEdgeRequest>,
    ) -> Result<Response<pb::SetEdgeResponse>, Status> {
        let edge = request
            .into_inner()
            .edge
            .ok_or_else(|| Status::invalid_argument("edge is required"))?;
        let agents = Agents::of(&self.api);
        let spec = edge_from_pb(&edge, &agents)?;
        let created = self
            .api
            .daemon
            .network()
            .set_edge(spec)
            .await
            .map_err(network_status)?;
        Ok(Response::new(pb::SetEdgeResponse { created }))
    }

    async fn delete_edge(
        &self,
        request: Request<pb::DeleteEdgeRequest>,
    ) -> Result<Response<pb::DeleteEdgeResponse>, Status> {
        let r = request.into_inner();
        let agents = Agents::of(&self.api);
        let src = agents.agent(&r.src, "src")?;
        let dst = agents.agent(&r.dst, "dst")?;
        self.api
            .daemon
            .network()
            .delete_edge(src, dst)
            .await
            .map_err(network_status)?;
        Ok(Response::new(pb::DeleteEdgeResponse {}))
    }

    async fn get_network_stats(
        &self,
        _request: Request<pb::GetNetworkStatsRequest>,
    ) -> Result<Response<pb::GetNetworkStatsResponse>, Status> {
        let s = self
            .api
            .daemon
            .network()
            .stats()
            .await
            .map_err(network_status)?;
        let agents = Agents::of(&self.api);
        Ok(Response::new(pb::GetNetworkStatsResponse {
            since: Some(timestamp(network_wall(s.since, s.at))),
            edges: s
                .edges
                .iter()
                .map(|e| pb::EdgeStats {
                    src: agents.name(e.src),
                    dst: agents.name(e.dst),
                    offered: e.offered,
                    delivered: e.delivered,
                    duplicated: e.duplicated,
                    // netemu counts independent and burst loss together.
                    dropped_loss: e.dropped_loss,
                    dropped_burst: 0,
                    dropped_partition: e.dropped_partition,
                    dropped_bandwidth: e.dropped_bandwidth + e.dropped_queue,
                    dropped_unreachable: e.dropped_unreachable + e.dropped_in_flight,
                    delay_mean: e.delay.mean().map(duration),
                    delay_max: e.delay.max().map(duration),
                    in_flight: u32::try_from(e.in_flight).unwrap_or(u32::MAX),
                    delay_p50: e.delay.p50().map(duration),
                    delay_p99: e.delay.p99().map(duration),
                    forwarded: e.forwarded,
                })
                .collect(),
            agents: s
                .agents
                .iter()
                .map(|a| pb::AgentStats {
                    name: agents.name(a.agent),
                    sent: a.sent,
                    received: a.received,
                    rejected: a.rejected,
                })
                .collect(),
        }))
    }

    async fn reset_network_stats(
        &self,
        _request: Request<pb::ResetNetworkStatsRequest>,
    ) -> Result<Response<pb::ResetNetworkStatsResponse>, Status> {
        self.api
            .daemon
            .network()
            .reset_stats()
            .await
            .map_err(network_status)?;
        Ok(Response::new(pb::ResetNetworkStatsResponse {}))
    }
}

/// `at` on the network's clock as wall time, given the network clock's `now`.
fn network_wall(at: Duration, now: Duration) -> SystemTime {
    SystemTime::now()
        .checked_sub(now.saturating_sub(at))
        .unwrap_or(SystemTime::UNIX_EPOCH)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn another_hosts_agent_is_named_agent_n_and_only_so() {
        assert_eq!(remote_agent("agent0"), Some(0));
        assert_eq!(remote_agent("agent15"), Some(15));
        assert_eq!(remote_agent("agent255"), Some(255));
        for bad in [
            "agent", "agent256", "agent03", "agent+1", "agent-1", "agentx", "cf3", "",
        ] {
            assert_eq!(remote_agent(bad), None, "{bad}");
        }
    }

    #[test]
    fn another_hosts_crazyflie_is_named_by_its_published_agent() {
        let remote = |name: &str, host: &str, agent: Option<u32>| RemoteAgent {
            name: name.into(),
            host: host.into(),
            agent,
        };
        // This host flies cf1 (agent 0); the lab's agents are 0-3. b's cf3 said agent 2, its
        // cf9 said none; c's cf4 said agent 7 (not in this host's list); c's cf5 claims
        // agent 2 too (b's cf3 keeps the name, first by name); a remote "cf1" is this
        // host's name and stays local.
        let a = Agents::new(
            vec![("cf1".into(), 0)],
            &[0, 1, 2, 3],
            vec![
                remote("cf3", "b", Some(2)),
                remote("cf9", "b", None),
                remote("cf4", "c", Some(7)),
                remote("cf5", "c", Some(2)),
                remote("cf1", "c", Some(3)),
                remote("cfx", "c", Some(300)),
            ],
        );
        assert_eq!(a.agent("cf1", "src").unwrap(), 0);
        assert_eq!(a.agent("cf3", "src").unwrap(), 2);
        assert_eq!(a.agent("cf5", "src").unwrap(), 2);
        assert_eq!(a.agent("agent2", "src").unwrap(), 2);
        assert_eq!(a.agent("agent3", "src").unwrap(), 3);
        assert_eq!(
            (a.name(0), a.name(1), a.name(2), a.name(3)),
            ("cf1".into(), "agent1".into(), "cf3".into(), "agent3".into())
        );
        let e = a.agent("cf9", "dst").unwrap_err();
        assert_eq!(e.code(), tonic::Code::NotFound, "{e:?}");
        assert!(
            e.message().contains("host \"b\"'s and has no agent"),
            "{e:?}"
        );
        let e = a.agent("cf4", "dst").unwrap_err();
        assert_eq!(e.code(), tonic::Code::NotFound, "{e:?}");
        assert!(
            e.message().contains("agent 7, which is not one of"),
            "{e:?}"
        );
        for unknown in ["cf8", "agent9", "agent0x", "cfx"] {
            let e = a.agent(unknown, "dst").unwrap_err();
            assert_eq!(e.code(), tonic::Code::NotFound, "{unknown}: {e:?}");
        }
        let e = a.agent("", "dst").unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument, "{e:?}");
    }

    #[test]
    fn link_models_translate_both_ways_and_bad_ones_are_refused() {
        let m = pb::LinkModel {
            delay: Some(duration(Duration::from_millis(50))),
            jitter: None,
            loss: 0.1,
            burst: None,
            duplicate: 0.0,
            bandwidth_bps: 256_000,
            queue_packets: 8,
        };
        let n = model_from_pb(Some(&m)).unwrap().unwrap();
        assert_eq!(n.delay, Duration::from_millis(50));
        assert_eq!(n.loss, netemu::Loss::Bernoulli(0.1));
        let back = model_to_pb(&n);
        assert_eq!(
            (back.loss, back.bandwidth_bps, back.queue_packets),
            (0.1, 256_000, 8)
        );
        for bad in [
            pb::LinkModel { loss: 1.5, ..m },
            pb::LinkModel {
                duplicate: f64::NAN,
                ..m
            },
            pb::LinkModel {
                delay: Some(prost_types::Duration {
                    seconds: -1,
                    nanos: 0,
                }),
                ..m
            },
            pb::LinkModel {
                delay: Some(duration(Duration::from_secs(11))),
                ..m
            },
            pb::LinkModel {
                burst: Some(pb::GilbertElliott {
                    p_good_to_bad: 0.1,
                    p_bad_to_good: 0.5,
                    loss_good: 0.0,
                    loss_bad: 1.0,
                }),
                ..m
            },
        ] {
            assert_eq!(
                model_from_pb(Some(&bad)).unwrap_err().code(),
                tonic::Code::InvalidArgument,
                "{bad:?}"
            );
        }
        assert_eq!(model_from_pb(None).unwrap(), None);
    }
}
