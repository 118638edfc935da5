//! The NatNet source: a tokio task around the `mocap` crate's sans-IO [`NatNetClient`].
//!
//! # A session
//! 1. Resolve `address` (`host[:command port]`, default [`natnet::COMMAND_PORT`]) and bind a
//!    command socket on `interface` (or any address), port 0.
//! 2. The client sends NAT_CONNECT (re-sent every second until answered). SERVERINFO names the
//!    bitstream version, the data port and whether frames are multicast.
//! 3. Frames: with `multicast_group` set in the config (or a server that says it multicasts),
//!    a data socket on `0.0.0.0:<data port>` joins the group on `interface`; otherwise
//!    (unicast) a data socket is bound on `<interface>:<data port>`, where Motive and our
//!    emitters send a unicast client's frames, and keep-alives hold the subscription. Datagrams
//!    on the command socket are fed to the client too (some servers send unicast frames there),
//!    so a data port already in use only costs a warning.
//! 4. NAT_REQUEST_MODELDEF after SERVERINFO (and again when a frame flags a change): the rigid
//!    body descriptions give the names frames refer to by id. Frames before the first model
//!    definition cannot be named and are dropped.
//! 5. Each frame's tracked bodies go through the config's frame transform to NED and, together,
//!    to the [`PoseSink`].
//!
//! A session ends when nothing arrives for [`NetTuning::silence_timeout`] (the server stopped
//! or restarted), when SERVERINFO does not come within [`NetTuning::connect_timeout`], or on a
//! socket error; the task then waits out the backoff and starts a new session. Shutdown sends
//! NAT_DISCONNECT.
//!
//! # Queues
//! One `MAX_PACKET` receive buffer per socket (a datagram is one message); the client's own
//! outbox (16) and event queue (64, oldest dropped and counted by the client). Nothing waits
//! on the sink.
//!
//! # Time
//! [`BodyPose::captured`] is the receive time minus the server's own latency from the frame
//! (camera mid-exposure to transmit, in SERVERINFO's clock ticks), capped at one second; zero
//! when the server does not fill those fields (pre-3.0 servers).

use std::net::{Ipv4Addr, SocketAddr};
use std::sync::Arc;
use std::time::Duration;

use mocap::natnet::{
    self, ClientConfig, ClientEvent, Frame, ModelDef, NatNetClient, ServerInfo, StreamMode,
};
use tokio::net::UdpSocket;
use tokio::time::Instant;
use tokio_util::sync::CancellationToken;

use super::net::{resolve, spawn_source, Base, Ended, NetTuning, Protocol, Source};
use super::{BodyPose, MocapError, MocapSource, PoseSink};
use crate::config::{MocapConfig, MocapKind};

/// Longest server-reported latency believed; anything larger is a clock glitch.
const MAX_REPORTED_LATENCY: Duration = Duration::from_secs(1);

const PROTOCOL: Protocol = Protocol {
    kind: MocapKind::Natnet,
    default_port: natnet::COMMAND_PORT,
    name: "natnet",
};

/// Starts a NatNet source with `tuning` ([`super::spawn_source`] starts one with
/// [`NetTuning::default`]).
pub fn spawn(
    config: &MocapConfig,
    tuning: NetTuning,
    sink: Arc<dyn PoseSink>,
    shutdown: CancellationToken,
) -> Result<MocapSource, MocapError> {
    spawn_source(config, &PROTOCOL, tuning, sink, shutdown, |base| Task {
        base,
        multicast_group: config.multicast_group,
        interface: config.interface,
    })
}

struct Task {
    base: Base,
    multicast_group: Option<Ipv4Addr>,
    interface: Option<Ipv4Addr>,
}

impl Source for Task {
    fn base(&mut self) -> &mut Base {
        &mut self.base
    }

    async fn session(&mut self, shutdown: &CancellationToken, got_frames: &mut bool) -> Ended {
        let server = match resolve(&self.base.host, self.base.port).await {
            Ok(a) => a,
            Err(e) => return Ended::Io(e),
        };
        let local = self.interface.unwrap_or(Ipv4Addr::UNSPECIFIED);
        let cmd = match UdpSocket::bind((local, 0)).await {
            Ok(s) => s,
            Err(e) => return Ended::Io(e),
        };
        let mut client = NatNetClient::new(ClientConfig {
            mode: if self.multicast_group.is_some() {
                StreamMode::Multicast
            } else {
                StreamMode::Unicast
            },
            ..ClientConfig::default()
        });
        let origin = Instant::now();
        let since = |t: Instant| t.saturating_duration_since(origin);
        client.start(Duration::ZERO);
        let mut data: Option<UdpSocket> = None;
        let mut cmd_buf = vec![0u8; natnet::MAX_PACKET];
        let mut data_buf = vec![0u8; natnet::MAX_PACKET];
        let mut last_rx = Instant::now();
        let mut poses: Vec<BodyPose> = Vec::new();
        loop {
            let now = Instant::now();
            while let Some(p) = client.poll_transmit(since(now)) {
                if let Err(e) = cmd.send_to(&p, server).await {
                    return Ended::Io(e);
                }
            }
            if client.server_info().is_none() {
                if now.saturating_duration_since(origin) > self.base.tuning.connect_timeout {
                    return Ended::Lost("no SERVERINFO");
                }
            } else if now.saturating_duration_since(last_rx) > self.base.tuning.silence_timeout {
                return Ended::Lost("server silent");
            }
            let wake = client
                .poll_timeout()
                .map_or(now + self.base.tuning.stats_interval, |t| origin + t)
                .min(self.base.keeper.next_publish())
                .min(now + self.base.tuning.stats_interval)
                .max(now + Duration::from_millis(1));
            let received = tokio::select! {
                () = shutdown.cancelled() => {
                    client.disconnect();
                    while let Some(p) = client.poll_transmit(since(Instant::now())) {
                        let _ = cmd.send_to(&p, server).await;
                    }
                    return Ended::Shutdown;
                }
                r = cmd.recv_from(&mut cmd_buf) => match r {
                    Ok((n, _from)) => cmd_buf.get(..n),
                    Err(e) => return Ended::Io(e),
                },
                r = recv_opt(data.as_ref(), &mut data_buf) => match r {
                    Ok((n, _from)) => data_buf.get(..n),
                    Err(e) => return Ended::Io(e),
                },
                () = tokio::time::sleep_until(wake) => None,
            };
            let now = Instant::now();
            if let Some(bytes) = received {
                last_rx = now;
                if let Err(e) = client.handle_datagram(since(now), bytes) {
                    self.base.keeper.decode_error(&e);
                }
            }
            while let Some(ev) = client.poll_event() {
                match ev {
                    ClientEvent::ServerInfo(info) => {
                        self.base.keeper.connected();
                        if data.is_none() {
                            data = self.open_data_socket(&info).await;
                        }
                    }
                    ClientEvent::Frame(f) => {
                        let Some(models) = client.model_def() else {
                            continue;
                        };
                        let clock_hz = client
                            .server_info()
                            .and_then(|s| s.connection)
                            .map_or(0, |c| c.clock_frequency);
                        poses.clear();
                        self.frame_poses(&f, models, clock_hz, now, &mut poses);
                        *got_frames = true;
                        self.base.sink.poses(&poses);
                        self.base.keeper.frame(now, &poses);
                    }
                    ClientEvent::ModelDef(m) => {
                        tracing::debug!(
                            bodies = m.rigid_bodies().count(),
                            "natnet model definitions"
                        );
                    }
                    ClientEvent::MessageString(s) => {
                        tracing::debug!(message = %s, "natnet server message")
                    }
                    ClientEvent::Response(_) => {}
                }
            }
            self.base.keeper.maybe_publish(now);
        }
    }
}

impl Task {
    /// The data socket for `info`'s data port: multicast when configured or when the server
    /// multicasts, else unicast. `None` (with a warning) when it cannot be set up: frames
    /// sent to the command socket still arrive.
    async fn open_data_socket(&mut self, info: &ServerInfo) -> Option<UdpSocket> {
        let conn = info.connection;
        let port = conn.map_or(natnet::DATA_PORT, |c| c.data_port);
        let group = self
            .multicast_group
            .or(conn.and_then(|c| c.multicast.then_some(c.multicast_group)));
        let iface = self.interface.unwrap_or(Ipv4Addr::UNSPECIFIED);
        let result = match group {
            Some(g) => match UdpSocket::bind((Ipv4Addr::UNSPECIFIED, port)).await {
                Ok(s) => s.join_multicast_v4(g, iface).map(|()| s),
                Err(e) => Err(e),
            },
            None => UdpSocket::bind((iface, port)).await,
        };
        match result {
            Ok(s) => {
                tracing::info!(port, ?group, "natnet data socket ready");
                Some(s)
            }
            Err(e) => {
                tracing::warn!(port, ?group, error = %e, "natnet data socket unavailable; only the command socket listens");
                self.base.keeper.io_error(&e);
                None
            }
        }
    }

    fn frame_poses(
        &self,
        f: &Frame,
        models: &ModelDef,
        clock_hz: u64,
        now: Instant,
        out: &mut Vec<BodyPose>,
    ) {
        let captured = now
            .checked_sub(reported_latency(f, clock_hz))
            .unwrap_or(now);
        for np in mocap::mapping::natnet_poses(f, models) {
            if let Some(p) =
                self.base
                    .transform
                    .to_ned(&np.name, np.pose.pos, np.pose.quat, captured)
            {
                out.push(p);
            }
        }
    }
}

/// Camera mid-exposure to transmit, from the frame's high-resolution timestamps.
fn reported_latency(f: &Frame, clock_hz: u64) -> Duration {
    if clock_hz == 0 || f.camera_mid_exposure == 0 || f.transmit < f.camera_mid_exposure {
        return Duration::ZERO;
    }
    let ticks = f.transmit - f.camera_mid_exposure;
    Duration::from_secs_f64(ticks as f64 / clock_hz as f64).min(MAX_REPORTED_LATENCY)
}

async fn recv_opt(s: Option<&UdpSocket>, buf: &mut [u8]) -> std::io::Result<(usize, SocketAddr)> {
    match s {
        Some(s) => s.recv_from(buf).await,
        None => std::future::pending().await,
    }
}

#[cfg(test)]
pub(crate) mod tests;
