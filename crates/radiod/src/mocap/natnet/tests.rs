//! The NatNet source against an in-test emitter built on the `mocap` crate's
//! [`NatNetServer`], over real loopback sockets (real time: sockets do not run on tokio's
//! paused clock). Waits are bounded by a generous deadline; nothing asserts on timing.

use std::collections::BTreeMap;
use std::net::{Ipv4Addr, SocketAddr};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use mocap::natnet::{
    self, ConnectionInfo, DataDescription, Frame, ModelDef, NatNetServer, RigidBodyData,
    RigidBodyDescription, ServerConfig, ServerInfo, Version,
};
use tokio::net::UdpSocket;
use tokio_util::sync::CancellationToken;

use super::spawn;
use crate::config::{FrameTransform, MocapConfig, MocapKind};
use crate::mocap::net::NetTuning;
use crate::mocap::{BodyPose, MocapStats, PoseSink};

const H: f32 = std::f32::consts::FRAC_1_SQRT_2;
/// z-up bodies: cf1 at (1, 2, 0.5) level, cf2 at (−0.5, 0.25, 1.5) yawed +90° (facing +y).
const BODIES: [(&str, i32, [f32; 3], [f32; 4]); 2] = [
    ("cf1", 1, [1.0, 2.0, 0.5], [0.0, 0.0, 0.0, 1.0]),
    ("cf2", 2, [-0.5, 0.25, 1.5], [0.0, 0.0, H, H]),
];
const CLOCK_HZ: u64 = 1_000_000;
const DEADLINE: Duration = Duration::from_secs(10);

/// Keeps the latest pose per body and counts frames.
#[derive(Default)]
pub(crate) struct Collect {
    pub(crate) latest: Mutex<BTreeMap<String, BodyPose>>,
}

impl PoseSink for Collect {
    fn poses(&self, frame: &[BodyPose]) {
        let mut l = self.latest.lock().unwrap();
        for p in frame {
            l.insert(p.body.clone(), p.clone());
        }
    }
}

pub(crate) fn tuning() -> NetTuning {
    NetTuning {
        backoff_min: Duration::from_millis(20),
        backoff_max: Duration::from_millis(200),
        silence_timeout: Duration::from_millis(500),
        connect_timeout: Duration::from_millis(500),
        stats_interval: Duration::from_millis(20),
    }
}

/// Waits until `f` holds for the published stats.
pub(crate) async fn wait_stats(
    rx: &mut tokio::sync::watch::Receiver<MocapStats>,
    what: &str,
    f: impl Fn(&MocapStats) -> bool,
) -> MocapStats {
    let r = tokio::time::timeout(DEADLINE, rx.wait_for(|s| f(s)))
        .await
        .map(|r| r.map(|s| s.clone()));
    match r {
        Ok(Ok(s)) => s,
        _ => panic!("timed out waiting for {what}: {:?}", *rx.borrow()),
    }
}

/// The expected NED poses of the z-up bodies under `zup_to_ned`.
pub(crate) fn check_ned(latest: &BTreeMap<String, BodyPose>) {
    let cf1 = &latest["cf1"];
    assert_eq!(cf1.position_ned_m, [1.0, -2.0, -0.5]);
    assert!(cf1.yaw_rad.abs() < 1e-6, "{}", cf1.yaw_rad);
    assert_eq!(cf1.quaternion, [0.0, 0.0, 0.0, 1.0]);
    let cf2 = &latest["cf2"];
    assert_eq!(cf2.position_ned_m, [-0.5, -0.25, -1.5]);
    // Facing +y in z-up (left) is facing west in NED: yaw −90°.
    assert!(
        (cf2.yaw_rad + std::f32::consts::FRAC_PI_2).abs() < 1e-5,
        "{}",
        cf2.yaw_rad
    );
    let q = cf2.quaternion;
    assert!((q[2] + H).abs() < 1e-5 && (q[3] - H).abs() < 1e-5, "{q:?}");
}

fn free_udp_port() -> u16 {
    std::net::UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn models() -> ModelDef {
    ModelDef {
        datasets: BODIES
            .iter()
            .map(|(name, id, _, _)| {
                DataDescription::RigidBody(RigidBodyDescription {
                    name: (*name).into(),
                    id: *id,
                    parent_id: -1,
                    offset: [0.0; 3],
                    markers: Vec::new(),
                })
            })
            .collect(),
    }
}

/// A NatNet server on 127.0.0.1: answers the command port, streams [`BODIES`] at 100 Hz to
/// `<client ip>:data_port` of every unicast subscriber, as Motive does.
struct Emitter {
    cmd: SocketAddr,
    stop: CancellationToken,
    task: tokio::task::JoinHandle<()>,
}

impl Emitter {
    async fn start(cmd_port: u16, data_port: u16, version: Version) -> Self {
        let cmd = UdpSocket::bind((Ipv4Addr::LOCALHOST, cmd_port))
            .await
            .unwrap();
        let addr = cmd.local_addr().unwrap();
        let data = UdpSocket::bind((Ipv4Addr::LOCALHOST, 0)).await.unwrap();
        let info = ServerInfo {
            app_name: "radiod test".into(),
            app_version: [1, 0, 0, 0],
            natnet_version: version,
            connection: Some(ConnectionInfo {
                clock_frequency: CLOCK_HZ,
                data_port,
                multicast: false,
                multicast_group: natnet::DEFAULT_MULTICAST_GROUP,
            }),
        };
        let mut server = NatNetServer::new(
            ServerConfig {
                info,
                client_timeout: Duration::from_secs(5),
                max_clients: 4,
            },
            models(),
        );
        let stop = CancellationToken::new();
        let s = stop.clone();
        let task = tokio::spawn(async move {
            let origin = tokio::time::Instant::now();
            let mut tick = tokio::time::interval(Duration::from_millis(10));
            let mut buf = vec![0u8; natnet::MAX_PACKET];
            let mut n = 0i32;
            loop {
                tokio::select! {
                    () = s.cancelled() => return,
                    r = cmd.recv_from(&mut buf) => {
                        let Ok((len, from)) = r else { continue };
                        let _ = server.handle_command(origin.elapsed(), from, &buf[..len]);
                        while let Some((to, bytes)) = server.poll_transmit() {
                            let _ = cmd.send_to(&bytes, to).await;
                        }
                    }
                    _ = tick.tick() => {
                        n += 1;
                        let now = origin.elapsed();
                        let ticks = now.as_micros() as u64;
                        let frame = Frame {
                            frame_number: n,
                            rigid_bodies: BODIES
                                .iter()
                                .map(|(_, id, p, q)| RigidBodyData {
                                    id: *id,
                                    position: *p,
                                    orientation: *q,
                                    mean_error: 0.0,
                                    params: 0x01,
                                })
                                .collect(),
                            timestamp: now.as_secs_f64(),
                            camera_mid_exposure: ticks,
                            camera_data_received: ticks + 2_000,
                            transmit: ticks + 5_000,
                            ..Frame::default()
                        };
                        let bytes = server.encode_frame(&frame).unwrap();
                        for to in server.unicast_subscribers(now) {
                            let _ = data.send_to(&bytes, (to.ip(), data_port)).await;
                        }
                    }
                }
            }
        });
        Emitter {
            cmd: addr,
            stop,
            task,
        }
    }

    async fn stop(self) {
        self.stop.cancel();
        let _ = self.task.await;
    }
}

fn config(cmd: SocketAddr) -> MocapConfig {
    MocapConfig {
        kind: MocapKind::Natnet,
        address: Some(cmd.to_string()),
        multicast_group: None,
        interface: Some(Ipv4Addr::LOCALHOST),
        frame: FrameTransform::default(),
        stale_after_ms: 200,
        room: crate::config::DEFAULT_ROOM.to_owned(),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unicast_names_positions_ned_and_yaw_in_3_0_and_4_1() {
    for version in [Version::V3_0, Version::V4_1] {
        let data_port = free_udp_port();
        let em = Emitter::start(0, data_port, version).await;
        let sink = Arc::new(Collect::default());
        let stop = CancellationToken::new();
        let mut src = spawn(&config(em.cmd), tuning(), sink.clone(), stop.clone()).unwrap();
        let s = wait_stats(&mut src.stats, "both bodies at 100 Hz-ish", |s| {
            s.connected
                && s.bodies.len() == 2
                && s.bodies.values().all(|b| b.poses >= 20 && b.rate_hz > 0.0)
        })
        .await;
        assert_eq!(s.connects, 1);
        assert_eq!(s.decode_errors, 0, "{s:?}");
        check_ned(&sink.latest.lock().unwrap());
        // The frames' reported 5 ms latency puts the capture estimate in the past.
        let p = sink.latest.lock().unwrap()["cf1"].clone();
        assert!(p.captured <= tokio::time::Instant::now());
        stop.cancel();
        src.task.await.unwrap();
        em.stop().await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn garbage_datagrams_are_counted_and_survived() {
    let data_port = free_udp_port();
    let em = Emitter::start(0, data_port, Version::V4_1).await;
    let sink = Arc::new(Collect::default());
    let stop = CancellationToken::new();
    let mut src = spawn(&config(em.cmd), tuning(), sink.clone(), stop.clone()).unwrap();
    let before = wait_stats(&mut src.stats, "first frames", |s| s.frames >= 5).await;
    let junk = UdpSocket::bind((Ipv4Addr::LOCALHOST, 0)).await.unwrap();
    let garbage: [&[u8]; 5] = [
        b"",
        b"\x07",
        b"\x07\x00\xff\xff", // frame header claiming more than is there
        b"\x07\x00\x04\x00\xff\xff\xff\xff", // a frame with a negative count
        b"\x63\x00\x00\x00", // unknown message id
    ];
    for g in garbage {
        junk.send_to(g, (Ipv4Addr::LOCALHOST, data_port))
            .await
            .unwrap();
    }
    let big = vec![0xAAu8; 4000];
    junk.send_to(&big, (Ipv4Addr::LOCALHOST, data_port))
        .await
        .unwrap();
    let s = wait_stats(&mut src.stats, "garbage counted", |s| s.decode_errors >= 6).await;
    assert!(s.last_error.is_some());
    // Still running and still delivering.
    let frames = s.frames;
    wait_stats(&mut src.stats, "frames after garbage", |s| {
        s.frames >= frames + 20 && s.connected
    })
    .await;
    assert!(before.connected);
    check_ned(&sink.latest.lock().unwrap());
    assert!(!src.task.is_finished());
    stop.cancel();
    src.task.await.unwrap();
    em.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn reconnects_after_a_server_restart() {
    let data_port = free_udp_port();
    let em = Emitter::start(0, data_port, Version::V4_1).await;
    let cmd = em.cmd;
    let sink = Arc::new(Collect::default());
    let stop = CancellationToken::new();
    let mut src = spawn(&config(cmd), tuning(), sink.clone(), stop.clone()).unwrap();
    wait_stats(&mut src.stats, "first session", |s| {
        s.connected && s.frames >= 5
    })
    .await;
    em.stop().await;
    let s = wait_stats(&mut src.stats, "silence noticed", |s| !s.connected).await;
    assert_eq!(s.disconnects, 1);
    // Down for a while: the client retries with backoff, never stops.
    tokio::time::sleep(Duration::from_millis(700)).await;
    assert!(!src.task.is_finished());
    sink.latest.lock().unwrap().clear();
    let em = Emitter::start(cmd.port(), data_port, Version::V3_1).await;
    let s = wait_stats(&mut src.stats, "second session", |s| {
        s.connects >= 2 && s.connected
    })
    .await;
    let frames = s.frames;
    wait_stats(&mut src.stats, "frames again", |s| s.frames >= frames + 10).await;
    check_ned(&sink.latest.lock().unwrap());
    stop.cancel();
    src.task.await.unwrap();
    em.stop().await;
}

#[tokio::test]
async fn refuses_what_it_cannot_serve() {
    let sink: Arc<dyn PoseSink> = Arc::new(Collect::default());
    let mut c = config("127.0.0.1:1510".parse().unwrap());
    c.address = None;
    let e = spawn(&c, tuning(), sink.clone(), CancellationToken::new()).unwrap_err();
    assert!(matches!(e, crate::mocap::MocapError::MissingAddress { .. }));
    c.address = Some("host:notaport".into());
    let e = spawn(&c, tuning(), sink.clone(), CancellationToken::new()).unwrap_err();
    assert!(matches!(e, crate::mocap::MocapError::BadAddress { .. }));
    c.kind = MocapKind::Sim;
    let e = crate::mocap::spawn_source(&c, sink.clone(), CancellationToken::new()).unwrap_err();
    assert_eq!(e, crate::mocap::MocapError::SimKind);
}

#[test]
fn refuses_without_a_runtime() {
    let sink: Arc<dyn PoseSink> = Arc::new(Collect::default());
    let c = config("127.0.0.1:1510".parse().unwrap());
    let e = spawn(&c, tuning(), sink, CancellationToken::new()).unwrap_err();
    assert_eq!(e, crate::mocap::MocapError::NoRuntime);
}
