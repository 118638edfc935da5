//! `net show|set|delete|complete`: the emulated agent-to-agent network (netemu).

use clap::{Args, Subcommand};
use radiod_api::v1 as pb;
use serde_json::json;

use super::{print_json, print_text, render, rpc, secs, Conn};
use crate::CliError;

#[derive(Debug, Subcommand)]
pub(crate) enum NetCommand {
    /// The graph in force, and with `--stats` the counters.
    Show {
        /// Also print per-edge and per-agent statistics.
        #[arg(long)]
        stats: bool,
    },
    /// Create the edge SRC -> DST, or replace its link model.
    Set {
        /// Sending Crazyflie.
        src: String,
        /// Receiving Crazyflie.
        dst: String,
        #[command(flatten)]
        model: ModelArgs,
    },
    /// Delete the edge SRC -> DST.
    Delete { src: String, dst: String },
    /// Replace the whole graph by a complete one over every Crazyflie (each hears every
    /// other), every edge with the given link model.
    Complete {
        #[command(flatten)]
        model: ModelArgs,
        /// Seed of the link models' generator (0: radiod picks one).
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
}

#[derive(Debug, Clone, Args)]
pub(crate) struct ModelArgs {
    /// One-way delay, milliseconds.
    #[arg(long, default_value_t = 0.0)]
    delay_ms: f64,
    /// Uniform extra delay up to this, milliseconds.
    #[arg(long, default_value_t = 0.0)]
    jitter_ms: f64,
    /// Independent loss probability, 0 to 1.
    #[arg(long, default_value_t = 0.0)]
    loss: f64,
    /// Duplication probability, 0 to 1.
    #[arg(long, default_value_t = 0.0)]
    duplicate: f64,
    /// Capacity, bits per second (0: unlimited).
    #[arg(long, default_value_t = 0)]
    bandwidth_bps: u64,
    /// Bandwidth queue length, packets (0: 16).
    #[arg(long, default_value_t = 0)]
    queue_packets: u32,
}

impl ModelArgs {
    fn model(&self) -> Result<pb::LinkModel, CliError> {
        Ok(pb::LinkModel {
            delay: Some(secs(self.delay_ms / 1e3, "--delay-ms")?),
            jitter: Some(secs(self.jitter_ms / 1e3, "--jitter-ms")?),
            loss: self.loss,
            burst: None,
            duplicate: self.duplicate,
            bandwidth_bps: self.bandwidth_bps,
            queue_packets: self.queue_packets,
        })
    }
}

fn ms(d: Option<&prost_types::Duration>) -> String {
    render::dur_s(d).map_or("0".to_owned(), |s| format!("{:.1}", s * 1e3))
}

pub(crate) async fn run(conn: &Conn, cmd: NetCommand) -> Result<(), CliError> {
    match cmd {
        NetCommand::Show { stats } => {
            let g = conn
                .network()
                .get_graph(pb::GetGraphRequest {})
                .await
                .map_err(rpc("GetGraph"))?
                .into_inner();
            let graph = g.graph.unwrap_or_default();
            let st = if stats {
                Some(
                    conn.network()
                        .get_network_stats(pb::GetNetworkStatsRequest {})
                        .await
                        .map_err(rpc("GetNetworkStats"))?
                        .into_inner(),
                )
            } else {
                None
            };
            if conn.json {
                return print_json(&json!({
                    "install_time": render::time(g.install_time.as_ref()),
                    "seed": graph.seed,
                    "edges": graph.edges.iter().map(|e| json!({
                        "src": e.src, "dst": e.dst,
                        "model": render::link_model(&e.model.unwrap_or_default()),
                    })).collect::<Vec<_>>(),
                    "partitions": graph.partitions.iter().map(|p| json!({
                        "label": p.label, "members": p.members,
                        "start_after_s": render::dur_s(p.start_after.as_ref()),
                        "duration_s": render::dur_s(p.duration.as_ref()),
                    })).collect::<Vec<_>>(),
                    "stats": st.as_ref().map(|s| json!({
                        "since": render::time(s.since.as_ref()),
                        "edges": s.edges.iter().map(|e| json!({
                            "src": e.src, "dst": e.dst, "offered": e.offered,
                            "delivered": e.delivered, "duplicated": e.duplicated,
                            "dropped_loss": e.dropped_loss, "dropped_burst": e.dropped_burst,
                            "dropped_partition": e.dropped_partition,
                            "dropped_bandwidth": e.dropped_bandwidth,
                            "dropped_unreachable": e.dropped_unreachable,
                            "delay_mean_s": render::dur_s(e.delay_mean.as_ref()),
                            "delay_max_s": render::dur_s(e.delay_max.as_ref()),
                            "in_flight": e.in_flight,
                        })).collect::<Vec<_>>(),
                        "agents": s.agents.iter().map(|a| json!({
                            "name": a.name, "sent": a.sent, "received": a.received,
                            "rejected": a.rejected,
                        })).collect::<Vec<_>>(),
                    })),
                }));
            }
            let mut t = render::Table::new(&[
                "SRC",
                "DST",
                "DELAY MS",
                "JITTER MS",
                "LOSS",
                "DUP",
                "BW BPS",
            ]);
            for e in &graph.edges {
                let m = e.model.unwrap_or_default();
                t.row(vec![
                    e.src.clone(),
                    e.dst.clone(),
                    ms(m.delay.as_ref()),
                    ms(m.jitter.as_ref()),
                    m.loss.to_string(),
                    m.duplicate.to_string(),
                    m.bandwidth_bps.to_string(),
                ]);
            }
            let mut text = format!("seed {}, {} edges\n", graph.seed, graph.edges.len());
            text.push_str(&t.render());
            for p in &graph.partitions {
                text.push_str(&format!(
                    "partition {:?}: {} from {} s for {} s\n",
                    p.label,
                    p.members.join(" "),
                    render::dur_s(p.start_after.as_ref()).unwrap_or(0.0),
                    render::dur_s(p.duration.as_ref()).unwrap_or(0.0)
                ));
            }
            if let Some(s) = st {
                let mut t = render::Table::new(&[
                    "SRC",
                    "DST",
                    "OFFERED",
                    "DELIVERED",
                    "DROPPED",
                    "MEAN MS",
                    "IN FLIGHT",
                ]);
                for e in &s.edges {
                    let dropped = e.dropped_loss
                        + e.dropped_burst
                        + e.dropped_partition
                        + e.dropped_bandwidth
                        + e.dropped_unreachable;
                    t.row(vec![
                        e.src.clone(),
                        e.dst.clone(),
                        e.offered.to_string(),
                        e.delivered.to_string(),
                        dropped.to_string(),
                        ms(e.delay_mean.as_ref()),
                        e.in_flight.to_string(),
                    ]);
                }
                text.push('\n');
                text.push_str(&t.render());
                let mut a = render::Table::new(&["AGENT", "SENT", "RECEIVED", "REJECTED"]);
                for s in &s.agents {
                    a.row(vec![
                        s.name.clone(),
                        s.sent.to_string(),
                        s.received.to_string(),
                        s.rejected.to_string(),
                    ]);
                }
                text.push('\n');
                text.push_str(&a.render());
            }
            print_text(&text)
        }
        NetCommand::Set { src, dst, model } => {
            let r = conn
                .network()
                .set_edge(pb::SetEdgeRequest {
                    edge: Some(pb::Edge {
                        src: src.clone(),
                        dst: dst.clone(),
                        model: Some(model.model()?),
                    }),
                })
                .await
                .map_err(rpc("SetEdge"))?
                .into_inner();
            if conn.json {
                print_json(&json!({"src": src, "dst": dst, "created": r.created}))
            } else {
                let how = if r.created { "created" } else { "replaced" };
                print_text(&format!("{src} -> {dst} {how}\n"))
            }
        }
        NetCommand::Delete { src, dst } => {
            conn.network()
                .delete_edge(pb::DeleteEdgeRequest {
                    src: src.clone(),
                    dst: dst.clone(),
                })
                .await
                .map_err(rpc("DeleteEdge"))?;
            if conn.json {
                print_json(&json!({"src": src, "dst": dst, "deleted": true}))
            } else {
                print_text(&format!("{src} -> {dst} deleted\n"))
            }
        }
        NetCommand::Complete { model, seed } => {
            let names: Vec<String> = conn
                .list_cfs(None)
                .await?
                .into_iter()
                .map(|c| c.name)
                .collect();
            let m = model.model()?;
            let mut edges = Vec::new();
            for s in &names {
                for d in &names {
                    if s != d {
                        edges.push(pb::Edge {
                            src: s.clone(),
                            dst: d.clone(),
                            model: Some(m),
                        });
                    }
                }
            }
            let r = conn
                .network()
                .set_graph(pb::SetGraphRequest {
                    graph: Some(pb::Graph {
                        edges,
                        partitions: Vec::new(),
                        seed,
                    }),
                })
                .await
                .map_err(rpc("SetGraph"))?
                .into_inner();
            let g = r.graph.unwrap_or_default();
            if conn.json {
                print_json(&json!({"edges": g.edges.len(), "seed": g.seed}))
            } else {
                print_text(&format!(
                    "complete graph over {}: {} edges, seed {}\n",
                    names.join(" "),
                    g.edges.len(),
                    g.seed
                ))
            }
        }
    }
}
