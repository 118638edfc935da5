//! The VRPN source against an in-test tracker server built on the `mocap` crate's
//! [`VrpnSession`] (server role), over real loopback TCP.

use std::net::{Ipv4Addr, SocketAddr};
use std::sync::Arc;
use std::time::Duration;

use mocap::vrpn::{encode_message, Channel, PosQuat, SessionConfig, VrpnSession, VrpnTime};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};
use tokio_util::sync::CancellationToken;

use super::spawn;
use crate::config::{FrameTransform, MocapConfig, MocapKind};
use crate::mocap::natnet::tests::{check_ned, tuning, wait_stats, Collect};

const H: f64 = std::f64::consts::FRAC_1_SQRT_2;
const BODIES: [(&str, [f64; 3], [f64; 4]); 2] = [
    ("cf1", [1.0, 2.0, 0.5], [0.0, 0.0, 0.0, 1.0]),
    ("cf2", [-0.5, 0.25, 1.5], [0.0, 0.0, H, H]),
];

/// What the server does with a connection.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Behaviour {
    /// Cookie, descriptions, then both bodies every 10 ms.
    Normal,
    /// A broken cookie: garbage from the first byte.
    BadCookie,
    /// A normal stream, then after a few reports an impossible message length.
    GarbageAfterReports,
    /// A normal stream with a well-framed NaN report for cf1 every 10th frame.
    NanReports,
}

struct Server {
    addr: SocketAddr,
    stop: CancellationToken,
    task: tokio::task::JoinHandle<()>,
}

impl Server {
    /// Serves connection `i` with `behaviours[i]` (the last one repeats).
    async fn start(port: u16, behaviours: Vec<Behaviour>) -> Self {
        let listener = TcpListener::bind((Ipv4Addr::LOCALHOST, port))
            .await
            .unwrap();
        let addr = listener.local_addr().unwrap();
        let stop = CancellationToken::new();
        let s = stop.clone();
        let task = tokio::spawn(async move {
            let mut conns = tokio::task::JoinSet::new();
            let mut i = 0usize;
            loop {
                tokio::select! {
                    () = s.cancelled() => return,
                    r = listener.accept() => {
                        let Ok((stream, _)) = r else { continue };
                        let b = behaviours
                            .get(i)
                            .or(behaviours.last())
                            .copied()
                            .unwrap_or(Behaviour::Normal);
                        i += 1;
                        conns.spawn(serve(stream, b, s.clone()));
                    }
                }
            }
        });
        Server { addr, stop, task }
    }

    async fn stop(self) {
        self.stop.cancel();
        let _ = self.task.await;
    }
}

async fn serve(mut stream: TcpStream, b: Behaviour, stop: CancellationToken) {
    if b == Behaviour::BadCookie {
        let _ = stream
            .write_all(b"HTTP/1.1 200 OK\r\n\r\nnot vrpn at all")
            .await;
        stop.cancelled().await;
        return;
    }
    let mut session = VrpnSession::new(SessionConfig::server(BODIES.iter().map(|b| b.0)));
    let mut tick = tokio::time::interval(Duration::from_millis(10));
    let mut buf = vec![0u8; 4096];
    let origin = tokio::time::Instant::now();
    let mut reports = 0u32;
    loop {
        tokio::select! {
            () = stop.cancelled() => return,
            r = stream.read(&mut buf) => match r {
                Ok(0) | Err(_) => return,
                Ok(n) => {
                    if session.handle_bytes(&buf[..n]).is_err() {
                        return;
                    }
                }
            },
            _ = tick.tick() => {
                if session.is_established() {
                    let t = VrpnTime::from_duration(origin.elapsed());
                    for (name, pos, quat) in BODIES {
                        let _ = session.send_pos_quat(t, name, PosQuat { sensor: 0, pos, quat });
                    }
                    reports += 1;
                }
            }
        }
        while session.poll_event().is_some() {}
        let mut out = Vec::new();
        while let Some(t) = session.poll_transmit() {
            if t.channel == Channel::Tcp {
                out.extend_from_slice(&t.bytes);
            }
        }
        if b == Behaviour::NanReports && reports > 0 && reports.is_multiple_of(10) {
            let bad = PosQuat {
                sensor: 0,
                pos: [f64::NAN, 0.0, 0.0],
                quat: [0.0, 0.0, 0.0, 1.0],
            };
            // Sender 0 is cf1, type 0 Pos_Quat: the server's first registrations.
            out.extend_from_slice(&encode_message(VrpnTime::default(), 0, 0, &bad.encode()));
        }
        if b == Behaviour::GarbageAfterReports && reports >= 10 {
            // A header whose length is smaller than the header itself.
            out.extend_from_slice(&[0, 0, 0, 3]);
            out.extend_from_slice(&[0u8; 20]);
        }
        if stream.write_all(&out).await.is_err() {
            return;
        }
        if b == Behaviour::GarbageAfterReports && reports >= 10 {
            stop.cancelled().await;
            return;
        }
    }
}

fn config(addr: SocketAddr) -> MocapConfig {
    MocapConfig {
        kind: MocapKind::Vrpn,
        address: Some(format!("tcp://{addr}")),
        multicast_group: None,
        interface: None,
        frame: FrameTransform::default(),
        stale_after_ms: 200,
        room: crate::config::DEFAULT_ROOM.to_owned(),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn names_positions_ned_and_yaw() {
    let server = Server::start(0, vec![Behaviour::Normal]).await;
    let sink = Arc::new(Collect::default());
    let stop = CancellationToken::new();
    let mut src = spawn(&config(server.addr), tuning(), sink.clone(), stop.clone()).unwrap();
    let s = wait_stats(&mut src.stats, "both bodies", |s| {
        s.connected && s.bodies.len() == 2 && s.bodies.values().all(|b| b.poses >= 20)
    })
    .await;
    assert_eq!(s.connects, 1);
    assert_eq!(s.decode_errors, 0, "{s:?}");
    assert!(
        s.bodies.values().all(|b| b.rate_hz > 0.0 && !b.stale),
        "{s:?}"
    );
    check_ned(&sink.latest.lock().unwrap());
    stop.cancel();
    src.task.await.unwrap();
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn garbage_bytes_are_counted_and_the_source_reconnects() {
    let server = Server::start(
        0,
        vec![
            Behaviour::BadCookie,
            Behaviour::GarbageAfterReports,
            Behaviour::Normal,
        ],
    )
    .await;
    let sink = Arc::new(Collect::default());
    let stop = CancellationToken::new();
    let mut src = spawn(&config(server.addr), tuning(), sink.clone(), stop.clone()).unwrap();
    // The bad cookie and the bad length are both decode errors; the third connection works.
    let s = wait_stats(&mut src.stats, "third connection streaming", |s| {
        s.decode_errors >= 2 && s.connected && s.connects >= 2 && s.frames >= 30
    })
    .await;
    assert!(s.disconnects >= 1, "{s:?}");
    let frames = s.frames;
    wait_stats(&mut src.stats, "still streaming", |s| {
        s.frames >= frames + 20
    })
    .await;
    check_ned(&sink.latest.lock().unwrap());
    stop.cancel();
    src.task.await.unwrap();
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn reconnects_after_a_server_restart() {
    let server = Server::start(0, vec![Behaviour::Normal]).await;
    let addr = server.addr;
    let sink = Arc::new(Collect::default());
    let stop = CancellationToken::new();
    let mut src = spawn(&config(addr), tuning(), sink.clone(), stop.clone()).unwrap();
    wait_stats(&mut src.stats, "first session", |s| {
        s.connected && s.frames >= 5
    })
    .await;
    server.stop().await;
    let s = wait_stats(&mut src.stats, "closed noticed", |s| !s.connected).await;
    assert_eq!(s.disconnects, 1);
    // Refused connections while the server is down are IO errors, retried with backoff.
    let s = wait_stats(&mut src.stats, "refused retries", |s| s.io_errors >= 2).await;
    assert!(!src.task.is_finished(), "{s:?}");
    sink.latest.lock().unwrap().clear();
    let server = Server::start(addr.port(), vec![Behaviour::Normal]).await;
    let s = wait_stats(&mut src.stats, "second session", |s| {
        s.connects >= 2 && s.connected
    })
    .await;
    let frames = s.frames;
    wait_stats(&mut src.stats, "frames again", |s| s.frames >= frames + 10).await;
    check_ned(&sink.latest.lock().unwrap());
    stop.cancel();
    src.task.await.unwrap();
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_reports_are_counted_and_the_session_goes_on() {
    let server = Server::start(0, vec![Behaviour::NanReports]).await;
    let sink = Arc::new(Collect::default());
    let stop = CancellationToken::new();
    let mut src = spawn(&config(server.addr), tuning(), sink.clone(), stop.clone()).unwrap();
    let s = wait_stats(&mut src.stats, "three NaN reports refused", |s| {
        s.decode_errors >= 3 && s.bodies.len() == 2
    })
    .await;
    // Refused by the session, not fatal: still the first connection.
    assert_eq!((s.connects, s.disconnects), (1, 0), "{s:?}");
    assert!(s.connected);
    check_ned(&sink.latest.lock().unwrap());
    stop.cancel();
    src.task.await.unwrap();
    server.stop().await;
}
