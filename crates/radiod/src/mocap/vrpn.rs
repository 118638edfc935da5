//! The VRPN source: a tokio task around the `mocap` crate's sans-IO [`VrpnSession`], in the
//! TCP-only connection style.
//!
//! # A session
//! The task connects to `address` (`host[:port]`, default [`vrpn::DEFAULT_PORT`]; a `tcp://`
//! prefix is accepted, as VRPN spells this style), both sides write their cookie, and the
//! server describes its senders (one per rigid body, e.g. `cf1`) and message types. Every
//! `vrpn_Tracker Pos_Quat` report of sensor 0 (the rigid body itself) is transformed to NED
//! and handed on; velocity and acceleration reports are skipped by the session.
//!
//! VRPN has no frames: each tracker reports on its own. The task hands the sink one batch per
//! read from the socket — every report that read completed, the newest per body — which is
//! one batch per server frame when the server writes a frame's reports together (Motive and
//! our emitters do).
//!
//! VRPN's default style (the client lobs a UDP "call me back" datagram and the server
//! connects to the client) needs a listening socket on radiod's side; this task does not
//! offer it. Every VRPN server accepts the TCP-only style too.
//!
//! # Failures
//! A message with bad contents (a NaN pose, a malformed name) is counted and the session
//! goes on. Lost framing (a bad cookie, an impossible length, the reassembly cap reached)
//! cannot be resynchronised in a byte stream: it is counted as a decode error and the task
//! reconnects, like it does when the server closes the stream, after
//! [`NetTuning::silence_timeout`] without a byte, or on a socket error, all with the bounded
//! backoff.
//!
//! # Queues
//! One 16 KiB read buffer; the session's reassembly buffer (capped by [`VrpnLimits`]), its
//! event queue (oldest dropped and counted) and its outbox (the client only writes its
//! cookie; a server's pings are not answered, so the outbox stays empty after setup).
//!
//! # Time
//! [`BodyPose::captured`] is the receive time: the report's timestamp is the server's wall
//! clock, which radiod has no offset for.
//!
//! [`VrpnLimits`]: mocap::vrpn::VrpnLimits

use std::sync::Arc;
use std::time::Duration;

use mocap::vrpn::{self, Channel, SessionConfig, VrpnEvent, VrpnSession};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;
use tokio::time::Instant;
use tokio_util::sync::CancellationToken;

use super::net::{resolve, spawn_source, Base, Ended, NetTuning, Protocol, Source};
use super::{BodyPose, MocapError, MocapSource, PoseSink};
use crate::config::{MocapConfig, MocapKind};

const READ_BUF: usize = 16 * 1024;

const PROTOCOL: Protocol = Protocol {
    kind: MocapKind::Vrpn,
    default_port: vrpn::DEFAULT_PORT,
    name: "vrpn",
};

/// Starts a VRPN source with `tuning` ([`super::spawn_source`] starts one with
/// [`NetTuning::default`]).
pub fn spawn(
    config: &MocapConfig,
    tuning: NetTuning,
    sink: Arc<dyn PoseSink>,
    shutdown: CancellationToken,
) -> Result<MocapSource, MocapError> {
    spawn_source(config, &PROTOCOL, tuning, sink, shutdown, |base| Task {
        base,
    })
}

struct Task {
    base: Base,
}

impl Source for Task {
    fn base(&mut self) -> &mut Base {
        &mut self.base
    }

    async fn session(&mut self, shutdown: &CancellationToken, got_poses: &mut bool) -> Ended {
        let addr = match resolve(&self.base.host, self.base.port).await {
            Ok(a) => a,
            Err(e) => return Ended::Io(e),
        };
        let stream = tokio::select! {
            () = shutdown.cancelled() => return Ended::Shutdown,
            r = tokio::time::timeout(self.base.tuning.connect_timeout, TcpStream::connect(addr)) => match r {
                Ok(Ok(s)) => s,
                Ok(Err(e)) => return Ended::Io(e),
                Err(_) => return Ended::Io(std::io::Error::new(
                    std::io::ErrorKind::TimedOut,
                    format!("VRPN connect to {addr} timed out"),
                )),
            },
        };
        // Latency over throughput: reports are small and each is wanted at once.
        let _ = stream.set_nodelay(true);
        let (mut rd, mut wr) = stream.into_split();
        let mut session = VrpnSession::new(SessionConfig::client());
        let mut buf = vec![0u8; READ_BUF];
        let mut batch: Vec<BodyPose> = Vec::new();
        let mut last_rx = Instant::now();
        loop {
            while let Some(t) = session.poll_transmit() {
                // The client announces no UDP port, so everything it sends is TCP.
                if t.channel == Channel::Tcp {
                    if let Err(e) = wr.write_all(&t.bytes).await {
                        return Ended::Io(e);
                    }
                }
            }
            let now = Instant::now();
            if now.saturating_duration_since(last_rx) > self.base.tuning.silence_timeout {
                return Ended::Lost("server silent");
            }
            let wake = self
                .base
                .keeper
                .next_publish()
                .min(now + self.base.tuning.stats_interval)
                .max(now + Duration::from_millis(1));
            let n = tokio::select! {
                () = shutdown.cancelled() => {
                    session.close();
                    while let Some(t) = session.poll_transmit() {
                        if t.channel == Channel::Tcp {
                            let _ = wr.write_all(&t.bytes).await;
                        }
                    }
                    return Ended::Shutdown;
                }
                r = rd.read(&mut buf) => match r {
                    Ok(0) => return Ended::Lost("server closed the connection"),
                    Ok(n) => Some(n),
                    Err(e) => return Ended::Io(e),
                },
                () = tokio::time::sleep_until(wake) => None,
            };
            let now = Instant::now();
            let mut framing_lost = false;
            if let Some(bytes) = n.and_then(|n| buf.get(..n)) {
                last_rx = now;
                if let Err(e) = session.handle_bytes(bytes) {
                    self.base.keeper.decode_error(&e);
                    framing_lost = true;
                }
            }
            batch.clear();
            let mut closed = false;
            while let Some(ev) = session.poll_event() {
                match ev {
                    VrpnEvent::Connected { minor_mismatch, .. } => {
                        if minor_mismatch {
                            tracing::info!("vrpn server speaks another minor version");
                        }
                        self.base.keeper.connected();
                    }
                    VrpnEvent::Update(u) if u.sensor == 0 => {
                        let Some(p) =
                            self.base
                                .transform
                                .to_ned(&u.sender_name, u.pos, u.quat, now)
                        else {
                            continue;
                        };
                        match batch.iter_mut().find(|b| b.body == p.body) {
                            Some(b) => *b = p,
                            None => batch.push(p),
                        }
                    }
                    VrpnEvent::Update(_) => {}
                    VrpnEvent::Rejected(e) => self.base.keeper.decode_error(&e),
                    VrpnEvent::Disconnected => closed = true,
                    VrpnEvent::RemoteSender(name) => tracing::debug!(%name, "vrpn sender"),
                    VrpnEvent::PeerUdp { .. } => {}
                }
            }
            if !batch.is_empty() {
                *got_poses = true;
                self.base.sink.poses(&batch);
                self.base.keeper.frame(now, &batch);
            }
            if framing_lost {
                return Ended::Lost("stream framing lost");
            }
            if closed {
                return Ended::Lost("server closed the connection");
            }
            self.base.keeper.maybe_publish(now);
        }
    }
}

#[cfg(test)]
mod tests;
