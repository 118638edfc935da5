//! `radiod.v1.Network`: the emulated agent-to-agent network (netemu inside radiod).
//!
//! The API names nodes by Crazyflie name; the router knows agent numbers. The map between them
//! is each Crazyflie's `agent` in the fleet; another federated host's agent `n` (one of
//! `[federation] agents` that no local Crazyflie has) is `agent<n>`, both ways, so a graph read
//! from one host can be set on another (docs/federation.md, "Computation across hosts"). Link models translate as follows: `loss` and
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
/// federated hosts, named `agent<n>` (as the statistics name them).
struct Agents {
    by_name: BTreeMap<String, u8>,
    by_agent: BTreeMap<u8, String>,
    /// `[federation] agents` that no local Crazyflie has: other hosts' (docs/federation.md,
    /// "Computation across hosts").
    remote: BTreeSet<u8>,
}

impl Agents {
    fn of(api: &Api) -> Agents {
        let fleet = api.daemon.fleet();
        let mut by_name = BTreeMap::new();
        let mut by_agent = BTreeMap::new();
        for n in fleet.names() {
            if let Some(a) = fleet.crazyflie_config(&n).ok().and_then(|c| c.agent) {
                by_name.insert(n.clone(), a);
                by_agent.insert(a, n);
            }
        }
        let remote = api
            .daemon
            .config()
            .network_agents()
            .into_iter()
            .filter(|a| !by_agent.contains_key(a))
            .collect();
        Agents {
            by_name,
            by_agent,
            remote,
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
        match remote_agent(name) {
            Some(a) if self.remote.contains(&a) => Ok(a),
            _ => Err(Status::not_found(format!(
                "{field}: {name:?} is not an agent of the network (no such Crazyflie, or it has \
                 no `agent`; another host's agent is `agent<n>`, n in `[federation] agents`)"
            ))),
        }
    }

    fn name(&self, agent: u8) -> String {
        self.by_agent
            .get(&agent)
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
