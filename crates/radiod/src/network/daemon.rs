//! The network as the daemon runs it: one submit pump per session, the routes from the
//! fleet, and the trace into the run recording.
//!
//! ```text
//!  SessionHandle::subscribe ─CfEvent::Computation─▶ pump ─submit(agent, packet)─▶ Network
//!  Network::subscribe ──▶ recording pump ──▶ Recording::record (/computation, when recording)
//! ```
//!
//! Each session's event bus is a bounded broadcast: a pump that falls behind loses the oldest
//! events (logged with the count), which for a consensus computation means a neighbour hears
//! one estimate fewer. The recording pump likewise skips what it lagged behind.

use std::collections::BTreeMap;

use tokio::sync::broadcast::error::RecvError;
use tokio::task::JoinHandle;
use tokio_util::sync::CancellationToken;

use super::{AgentRoute, Network, NetworkError, NetworkHandle, NetworkOptions};
use crate::config::Config;
use crate::daemon::Recording;
use crate::fleet::{CfEvent, Fleet, SessionHandle};

/// Starts the network over `fleet`'s sessions with `config`'s `[network]`, and the pumps.
/// `positions_m` (by agent) is needed only for `topology = "knn"`.
pub fn start(
    config: &Config,
    fleet: &Fleet,
    recording: &Recording,
    positions_m: Option<&BTreeMap<u8, [f64; 3]>>,
    shutdown: &CancellationToken,
) -> Result<(NetworkHandle, Vec<JoinHandle<()>>), NetworkError> {
    let mut routes = BTreeMap::new();
    let mut sessions = Vec::new();
    for (name, h) in fleet.sessions() {
        if let Some(agent) = fleet.crazyflie_config(&name).ok().and_then(|c| c.agent) {
            routes.insert(agent, route(&h));
            sessions.push((agent, h));
        }
    }
    let (net, join) = Network::spawn_from_config(
        config,
        NetworkOptions::default(),
        routes,
        positions_m,
        None,
        shutdown.child_token(),
    )?;
    let mut tasks = vec![join];
    for (agent, h) in &sessions {
        tasks.push(attach(&net, *agent, h, shutdown));
    }
    tasks.push(record(&net, recording.clone(), shutdown.child_token()));
    tracing::info!(agents = sessions.len(), "computation network started");
    Ok((net, tasks))
}

/// Where a session's Crazyflie is reached.
pub fn route(h: &SessionHandle) -> AgentRoute {
    AgentRoute {
        scheduler: h.scheduler().clone(),
        cf: h.id(),
    }
}

/// Forwards a session's computation packets to the network, as agent `agent`, until the
/// session ends or `shutdown`.
pub fn attach(
    net: &NetworkHandle,
    agent: u8,
    h: &SessionHandle,
    shutdown: &CancellationToken,
) -> JoinHandle<()> {
    let mut events = h.subscribe();
    let net = net.clone();
    let stop = shutdown.child_token();
    let name = h.name().to_owned();
    tokio::spawn(async move {
        loop {
            let ev = tokio::select! {
                () = stop.cancelled() => return,
                ev = events.recv() => ev,
            };
            match ev {
                Ok(CfEvent::Computation { packet, .. }) => {
                    // A full input queue is counted by the network (NetworkStats).
                    let _ = net.submit(agent, &packet);
                }
                Ok(_) => {}
                Err(RecvError::Lagged(n)) => {
                    tracing::warn!(cf = %name, lost = n, "network pump fell behind a session's events");
                }
                Err(RecvError::Closed) => return,
            }
        }
    })
}

fn record(net: &NetworkHandle, rec: Recording, stop: CancellationToken) -> JoinHandle<()> {
    let mut trace = net.subscribe();
    tokio::spawn(async move {
        loop {
            let ev = tokio::select! {
                () = stop.cancelled() => return,
                ev = trace.recv() => ev,
            };
            match ev {
                // `false` (not recording, or the recorder's queue full) needs nothing from us.
                Ok(t) => {
                    let _ = rec.record(t.packet.clone());
                }
                Err(RecvError::Lagged(n)) => {
                    tracing::warn!(lost = n, "recording fell behind the computation network");
                }
                Err(RecvError::Closed) => return,
            }
        }
    })
}
