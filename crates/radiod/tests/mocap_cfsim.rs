//! radiod's NatNet and VRPN sources against the simulator's mocap stream, end to end over
//! loopback: a `sim::crazyflie::Fleet` steps in real time, `sim::mocap_stream` turns the
//! world's mocap frames into z-up rigid bodies `cf1`..`cfN` (exactly as `cfsim --natnet/--vrpn`
//! does), the `mocap` crate's NatNet server and VRPN session put them on real sockets, and
//! radiod's sources must read back every vehicle at its true NED position.
//!
//! The socket shell here is the test's own (tokio) rather than cfsim's binary, which an
//! integration test of another crate cannot build; everything that decides what is on the
//! wire (names, ids, the z-up conversion, timestamps) is the library code cfsim uses, and
//! `tests/python/mocap/test_cfsim_motioncapture.py` runs cfsim itself against libmotioncapture.
#![cfg(feature = "sim")]

use std::collections::BTreeMap;
use std::net::{Ipv4Addr, SocketAddr};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use mocap::natnet::{self, ConnectionInfo, NatNetServer, ServerConfig, ServerInfo, Version};
use mocap::vrpn::{Channel, SessionConfig, VrpnSession, VrpnTime};
use radiod::config::{FrameTransform, MocapConfig, MocapKind};
use radiod::mocap::{spawn_source, BodyPose, MocapStats, PoseSink};
use sim::crazyflie::{Fleet, FleetConfig, NullCore};
use sim::mocap_stream::{MocapStream, NATNET_CLOCK_HZ};
use sim::{SimTime, WorldConfig};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream, UdpSocket};
use tokio_util::sync::CancellationToken;

const N: usize = 3;
const DEADLINE: Duration = Duration::from_secs(20);

#[derive(Default)]
struct Collect(Mutex<BTreeMap<String, BodyPose>>);

impl PoseSink for Collect {
    fn poses(&self, frame: &[BodyPose]) {
        let mut l = self.0.lock().unwrap();
        for p in frame {
            l.insert(p.body.clone(), p.clone());
        }
    }
}

async fn wait_stats(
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

fn free_udp_port() -> u16 {
    std::net::UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

struct Emitter {
    natnet: SocketAddr,
    vrpn: SocketAddr,
    /// Each vehicle's true NED position (they sit on the floor, motors off).
    truth: Vec<[f64; 3]>,
    stop: CancellationToken,
    task: tokio::task::JoinHandle<()>,
}

async fn start_emitter() -> Emitter {
    let mut fleet = Fleet::new(
        FleetConfig {
            world: WorldConfig {
                vehicle_count: N,
                seed: 11,
                grid_spacing_m: 0.75,
                ..WorldConfig::default()
            },
            ..FleetConfig::default()
        },
        |_| Box::new(NullCore::default()),
    )
    .unwrap();
    let names: Vec<String> = (0..N)
        .map(|i| fleet.world().vehicle_name(i).unwrap().to_owned())
        .collect();
    let truth = (0..N)
        .map(|i| {
            let p = fleet.world().truth(i).unwrap().body.position_ned_m;
            [p.x, p.y, p.z]
        })
        .collect();
    let mut stream = MocapStream::new(names.clone());
    let cmd = UdpSocket::bind((Ipv4Addr::LOCALHOST, 0)).await.unwrap();
    let natnet_addr = cmd.local_addr().unwrap();
    let data = UdpSocket::bind((Ipv4Addr::LOCALHOST, 0)).await.unwrap();
    let data_port = free_udp_port();
    let mut server = NatNetServer::new(
        ServerConfig {
            info: ServerInfo {
                app_name: "cfsim (test shell)".into(),
                app_version: [0, 1, 0, 0],
                natnet_version: Version::V4_1,
                connection: Some(ConnectionInfo {
                    clock_frequency: NATNET_CLOCK_HZ,
                    data_port,
                    multicast: false,
                    multicast_group: natnet::DEFAULT_MULTICAST_GROUP,
                }),
            },
            client_timeout: Duration::from_secs(60),
            max_clients: 4,
        },
        stream.model_def(),
    );
    let listener = TcpListener::bind((Ipv4Addr::LOCALHOST, 0)).await.unwrap();
    let vrpn_addr = listener.local_addr().unwrap();
    let stop = CancellationToken::new();
    let s = stop.clone();
    let task = tokio::spawn(async move {
        let origin = tokio::time::Instant::now();
        let mut tick = tokio::time::interval(Duration::from_millis(5));
        let mut buf = vec![0u8; natnet::MAX_PACKET];
        let mut vbuf = vec![0u8; 4096];
        let mut conn: Option<(TcpStream, VrpnSession)> = None;
        loop {
            let mut out = Vec::new();
            tokio::select! {
                () = s.cancelled() => return,
                r = cmd.recv_from(&mut buf) => {
                    if let Ok((n, from)) = r {
                        let _ = server.handle_command(origin.elapsed(), from, &buf[..n]);
                        while let Some((to, bytes)) = server.poll_transmit() {
                            let _ = cmd.send_to(&bytes, to).await;
                        }
                    }
                }
                r = listener.accept() => {
                    if let Ok((st, _)) = r {
                        conn = Some((st, VrpnSession::new(SessionConfig::server(names.clone()))));
                    }
                }
                r = read_opt(conn.as_mut().map(|c| &mut c.0), &mut vbuf) => match r {
                    Ok(n) if n > 0 => {
                        if let Some((_, sess)) = conn.as_mut() {
                            if sess.handle_bytes(&vbuf[..n]).is_err() {
                                conn = None;
                            }
                        }
                    }
                    _ => conn = None,
                },
                _ = tick.tick() => {
                    let wall = origin.elapsed();
                    let target = SimTime(wall.as_nanos() as u64);
                    let mut steps = 0;
                    while fleet.now() < target && steps < 100 {
                        fleet.step_with_mocap(|i, f| stream.handle_frame(i, f)).unwrap();
                        steps += 1;
                        if let Some(frame) = stream.poll_frame(fleet.now()) {
                            let bytes = server.encode_frame(&frame.natnet()).unwrap();
                            for to in server.unicast_subscribers(wall) {
                                let _ = data.send_to(&bytes, (to.ip(), data_port)).await;
                            }
                            if let Some((_, sess)) = conn.as_mut() {
                                if sess.is_established() {
                                    let t = VrpnTime::from_duration(wall);
                                    for (name, r) in frame.vrpn_reports() {
                                        let _ = sess.send_pos_quat(t, name, r);
                                    }
                                }
                            }
                        }
                    }
                }
            }
            if let Some((st, sess)) = conn.as_mut() {
                while sess.poll_event().is_some() {}
                while let Some(t) = sess.poll_transmit() {
                    if t.channel == Channel::Tcp {
                        out.extend_from_slice(&t.bytes);
                    }
                }
                if !out.is_empty() && st.write_all(&out).await.is_err() {
                    conn = None;
                }
            }
        }
    });
    Emitter {
        natnet: natnet_addr,
        vrpn: vrpn_addr,
        truth,
        stop,
        task,
    }
}

async fn read_opt(s: Option<&mut TcpStream>, buf: &mut [u8]) -> std::io::Result<usize> {
    match s {
        Some(s) => s.read(buf).await,
        None => std::future::pending().await,
    }
}

fn check_against_truth(latest: &BTreeMap<String, BodyPose>, truth: &[[f64; 3]]) {
    let names: Vec<&str> = latest.keys().map(String::as_str).collect();
    assert_eq!(names, ["cf1", "cf2", "cf3"]);
    for (i, t) in truth.iter().enumerate() {
        let p = &latest[&format!("cf{}", i + 1)];
        for k in 0..3 {
            // Mocap noise is 0.5 mm σ.
            let err = (f64::from(p.position_ned_m[k]) - t[k]).abs();
            assert!(
                err < 0.005,
                "cf{} axis {k}: {:?} vs {t:?}",
                i + 1,
                p.position_ned_m
            );
        }
        // Level and facing north on the floor (attitude noise 0.2° σ).
        assert!(p.yaw_rad.abs() < 0.03, "cf{} yaw {}", i + 1, p.yaw_rad);
        assert!(p.quaternion[3] > 0.999, "cf{} {:?}", i + 1, p.quaternion);
    }
    // Distinct grid positions: names really map to their own vehicles.
    assert!(truth.windows(2).all(|w| w[0] != w[1]));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn natnet_and_vrpn_read_every_sim_vehicle_in_ned() {
    let em = start_emitter().await;
    let stop = CancellationToken::new();
    let mut sources = Vec::new();
    for (kind, addr) in [(MocapKind::Natnet, em.natnet), (MocapKind::Vrpn, em.vrpn)] {
        let sink = Arc::new(Collect::default());
        let config = MocapConfig {
            kind,
            address: Some(addr.to_string()),
            multicast_group: None,
            interface: Some(Ipv4Addr::LOCALHOST),
            frame: FrameTransform::default(),
            stale_after_ms: 200,
            room: radiod::config::DEFAULT_ROOM.to_owned(),
        };
        let src = spawn_source(&config, sink.clone(), stop.clone()).unwrap();
        sources.push((kind, sink, src));
    }
    for (kind, sink, src) in &mut sources {
        let s = wait_stats(&mut src.stats, &format!("{kind:?}: every body"), |s| {
            s.connected && s.bodies.len() == N && s.bodies.values().all(|b| b.poses >= 20)
        })
        .await;
        assert_eq!(s.decode_errors, 0, "{kind:?}: {s:?}");
        check_against_truth(&sink.0.lock().unwrap(), &em.truth);
    }
    stop.cancel();
    for (_, _, src) in sources {
        src.task.await.unwrap();
    }
    em.stop.cancel();
    em.task.await.unwrap();
}
