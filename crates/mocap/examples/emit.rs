//! A tiny NatNet / VRPN emitter over real sockets, for testing mocap clients end to end.
//!
//! The library is sans-IO; this example is the thin IO shell around it (std::net only, loopback
//! by default). It streams two rigid bodies with fixed, known poses:
//! `cf1` at (1.0, 2.0, 0.5), identity orientation, and `cf2` at (-0.5, 0.25, 1.5), yawed +90°
//! about z. It stops by itself after `--duration-s` seconds.
//!
//! ```text
//! cargo run -p mocap --example emit -- --natnet 127.0.0.1:1510 [--natnet-data-port 1511]
//!     [--natnet-version 4.1] [--vrpn 127.0.0.1:3883] [--rate-hz 100] [--duration-s 30]
//!     [--vrpn-capture FILE] [--vrpn-udp]
//! ```
//!
//! `--vrpn-udp` sends tracker reports over UDP to the port a client announces (as VRPN servers
//! do for low-latency messages in the callback style); without it everything goes over TCP.
//!
//! `--vrpn-capture` saves the first 64 KiB a VRPN client sends on its first connection (used to
//! record real clients' handshakes as test vectors). On each VRPN disconnect the session's
//! counters are logged, so a test can check that nothing a real client sent was rejected.
//!
//! NatNet is served unicast: NAT_CONNECT/NAT_REQUEST_MODELDEF on the command address are
//! answered, and frames go to the data port on the IP of every client that connected (where
//! libmotioncapture and the NatNet SDK bind their data sockets). VRPN accepts both connection
//! styles on one port: a TCP connect (TCP-only clients) and a UDP "call me back" datagram,
//! which is answered by connecting back to the datagram's source IP (never to the host named
//! inside it, so the emitter only ever dials the address that reached it).

use std::collections::BTreeSet;
use std::io::{ErrorKind, Read, Write};
use std::net::{IpAddr, SocketAddr, TcpListener, TcpStream, UdpSocket};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use mocap::natnet::{
    self, ConnectionInfo, DataDescription, Frame, ModelDef, NatNetServer, RigidBodyData,
    RigidBodyDescription, RigidBodyMarker, ServerConfig, ServerInfo, Version,
};
use mocap::vrpn::{Channel, LobRequest, PosQuat, SessionConfig, VrpnSession, VrpnTime};

const BODIES: [(&str, i32, [f64; 3], [f64; 4]); 2] = [
    ("cf1", 1, [1.0, 2.0, 0.5], [0.0, 0.0, 0.0, 1.0]),
    (
        "cf2",
        2,
        [-0.5, 0.25, 1.5],
        [
            0.0,
            0.0,
            std::f64::consts::FRAC_1_SQRT_2,
            std::f64::consts::FRAC_1_SQRT_2,
        ],
    ),
];
const MAX_VRPN_CONNECTIONS: usize = 8;
const MAX_PENDING_BYTES: usize = 1 << 20;

struct Args {
    natnet: Option<SocketAddr>,
    natnet_data_port: Option<u16>,
    natnet_version: Version,
    vrpn: Option<SocketAddr>,
    rate_hz: f64,
    duration: Duration,
    vrpn_capture: Option<std::path::PathBuf>,
    vrpn_udp: bool,
}

fn parse_args() -> Result<Args> {
    let mut a = Args {
        natnet: None,
        natnet_data_port: None,
        natnet_version: Version::V4_1,
        vrpn: None,
        rate_hz: 100.0,
        duration: Duration::from_secs(30),
        vrpn_capture: None,
        vrpn_udp: false,
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut val = || it.next().with_context(|| format!("{flag} needs a value"));
        match flag.as_str() {
            "--natnet" => a.natnet = Some(val()?.parse()?),
            "--natnet-data-port" => a.natnet_data_port = Some(val()?.parse()?),
            "--natnet-version" => {
                let v = val()?;
                let (maj, min) = v.split_once('.').context("version is MAJOR.MINOR")?;
                a.natnet_version = Version::new(maj.parse()?, min.parse()?);
            }
            "--vrpn" => a.vrpn = Some(val()?.parse()?),
            "--rate-hz" => a.rate_hz = val()?.parse()?,
            "--duration-s" => a.duration = Duration::from_secs_f64(val()?.parse()?),
            "--vrpn-capture" => a.vrpn_capture = Some(val()?.into()),
            "--vrpn-udp" => a.vrpn_udp = true,
            other => bail!("unknown argument {other}"),
        }
    }
    if a.natnet.is_none() && a.vrpn.is_none() {
        bail!("give --natnet ADDR and/or --vrpn ADDR");
    }
    if !(a.rate_hz > 0.0 && a.rate_hz <= 1000.0) {
        bail!("--rate-hz must be in (0, 1000]");
    }
    Ok(a)
}

fn model_def() -> ModelDef {
    let datasets = BODIES
        .iter()
        .map(|(name, id, _, _)| {
            DataDescription::RigidBody(RigidBodyDescription {
                name: (*name).into(),
                id: *id,
                parent_id: -1,
                // Zero: some clients (libmotioncapture) add the offset to streamed positions.
                offset: [0.0; 3],
                markers: (0..3)
                    .map(|m| RigidBodyMarker {
                        offset: [0.01 * m as f32, 0.0, 0.0],
                        active_label: 0,
                        name: format!("{name}_m{m}"),
                    })
                    .collect(),
            })
        })
        .collect();
    ModelDef { datasets }
}

fn natnet_frame(n: i32, t: Duration, clock_hz: u64) -> Frame {
    let ticks = (t.as_secs_f64() * clock_hz as f64) as u64;
    Frame {
        frame_number: n,
        rigid_bodies: BODIES
            .iter()
            .map(|(_, id, p, q)| RigidBodyData {
                id: *id,
                position: p.map(|v| v as f32),
                orientation: q.map(|v| v as f32),
                mean_error: 0.0001,
                params: 0x01,
            })
            .collect(),
        timestamp: t.as_secs_f64(),
        camera_mid_exposure: ticks,
        camera_data_received: ticks + clock_hz / 1000,
        transmit: ticks + clock_hz / 500,
        ..Frame::default()
    }
}

struct NatNetEmitter {
    sock: UdpSocket,
    data_sock: UdpSocket,
    server: NatNetServer,
    data_port: u16,
    clients: BTreeSet<IpAddr>,
    clock_hz: u64,
}

impl NatNetEmitter {
    fn new(addr: SocketAddr, data_port: u16, version: Version) -> Result<Self> {
        let sock = UdpSocket::bind(addr).with_context(|| format!("bind NatNet {addr}"))?;
        sock.set_nonblocking(true)?;
        let data_sock = UdpSocket::bind(SocketAddr::new(addr.ip(), 0))?;
        let clock_hz = 10_000_000;
        let info = ServerInfo {
            app_name: "mocap emit".into(),
            app_version: [3, 1, 0, 0],
            natnet_version: version,
            connection: Some(ConnectionInfo {
                clock_frequency: clock_hz,
                data_port,
                multicast: false,
                multicast_group: natnet::DEFAULT_MULTICAST_GROUP,
            }),
        };
        let server = NatNetServer::new(
            ServerConfig {
                info,
                client_timeout: Duration::from_secs(3600),
                max_clients: 16,
            },
            model_def(),
        );
        eprintln!("natnet: command {addr}, frames to <client ip>:{data_port}, NatNet {version}");
        Ok(Self {
            sock,
            data_sock,
            server,
            data_port,
            clients: BTreeSet::new(),
            clock_hz,
        })
    }

    fn poll(&mut self, now: Duration) -> Result<()> {
        let mut buf = [0u8; natnet::MAX_PACKET];
        loop {
            match self.sock.recv_from(&mut buf) {
                Ok((n, from)) => {
                    let bytes = buf.get(..n).unwrap_or(&[]);
                    match self.server.handle_command(now, from, bytes) {
                        Ok(()) => {
                            if self.clients.insert(from.ip()) {
                                eprintln!("natnet: client {from}");
                            }
                        }
                        Err(e) => eprintln!("natnet: bad command from {from}: {e}"),
                    }
                }
                Err(e) if e.kind() == ErrorKind::WouldBlock => break,
                Err(e) => return Err(e.into()),
            }
        }
        while let Some((to, bytes)) = self.server.poll_transmit() {
            self.sock.send_to(&bytes, to)?;
        }
        Ok(())
    }

    fn emit(&mut self, n: i32, now: Duration) -> Result<()> {
        let frame = natnet_frame(n, now, self.clock_hz);
        let bytes = self.server.encode_frame(&frame)?;
        for ip in &self.clients {
            // A client that went away makes the kernel report ECONNREFUSED on a later send;
            // that is not the emitter's problem.
            let _ = self
                .data_sock
                .send_to(&bytes, SocketAddr::new(*ip, self.data_port));
        }
        Ok(())
    }
}

struct VrpnConn {
    stream: TcpStream,
    peer: SocketAddr,
    session: VrpnSession,
    pending: Vec<u8>,
    alive: bool,
    capture: Option<(std::path::PathBuf, Vec<u8>)>,
    udp_sent: u64,
}

const MAX_CAPTURE_BYTES: usize = 64 * 1024;

struct VrpnEmitter {
    listener: TcpListener,
    lob_sock: UdpSocket,
    udp_out: UdpSocket,
    conns: Vec<VrpnConn>,
    lobbed: BTreeSet<SocketAddr>,
    capture: Option<std::path::PathBuf>,
    prefer_udp: bool,
}

impl VrpnEmitter {
    fn new(
        addr: SocketAddr,
        capture: Option<std::path::PathBuf>,
        prefer_udp: bool,
    ) -> Result<Self> {
        let listener = TcpListener::bind(addr).with_context(|| format!("bind VRPN TCP {addr}"))?;
        listener.set_nonblocking(true)?;
        let lob_sock = UdpSocket::bind(addr).with_context(|| format!("bind VRPN UDP {addr}"))?;
        lob_sock.set_nonblocking(true)?;
        let udp_out = UdpSocket::bind(SocketAddr::new(addr.ip(), 0))?;
        eprintln!("vrpn: listening on {addr} (TCP connect or UDP callback)");
        Ok(Self {
            listener,
            lob_sock,
            udp_out,
            conns: Vec::new(),
            lobbed: BTreeSet::new(),
            capture,
            prefer_udp,
        })
    }

    fn add(&mut self, stream: TcpStream, peer: SocketAddr, how: &str) -> Result<()> {
        if self.conns.len() >= MAX_VRPN_CONNECTIONS {
            eprintln!("vrpn: refusing {peer}: too many connections");
            return Ok(());
        }
        stream.set_nonblocking(true)?;
        stream.set_nodelay(true)?;
        eprintln!("vrpn: {how} {peer}");
        let mut config = SessionConfig::server(BODIES.iter().map(|b| b.0));
        config.prefer_udp = self.prefer_udp;
        self.conns.push(VrpnConn {
            stream,
            peer,
            session: VrpnSession::new(config),
            pending: Vec::new(),
            alive: true,
            // Only the first connection is captured.
            capture: self.capture.take().map(|p| (p, Vec::new())),
            udp_sent: 0,
        });
        Ok(())
    }

    fn poll(&mut self) -> Result<()> {
        loop {
            match self.listener.accept() {
                Ok((s, peer)) => self.add(s, peer, "accepted")?,
                Err(e) if e.kind() == ErrorKind::WouldBlock => break,
                Err(e) => return Err(e.into()),
            }
        }
        let mut buf = [0u8; 2048];
        loop {
            match self.lob_sock.recv_from(&mut buf) {
                Ok((n, from)) => match LobRequest::decode(buf.get(..n).unwrap_or(&[])) {
                    Ok(lob) => {
                        // Dial the source IP of the datagram, at the port it asked for.
                        let target = SocketAddr::new(from.ip(), lob.port);
                        if self.lobbed.insert(target) {
                            match TcpStream::connect_timeout(&target, Duration::from_secs(2)) {
                                Ok(s) => self.add(s, target, "called back")?,
                                Err(e) => eprintln!("vrpn: callback to {target} failed: {e}"),
                            }
                        }
                    }
                    Err(e) => eprintln!("vrpn: bad lob from {from}: {e}"),
                },
                Err(e) if e.kind() == ErrorKind::WouldBlock => break,
                Err(e) => return Err(e.into()),
            }
        }
        for c in &mut self.conns {
            c.pump(&self.udp_out);
        }
        self.conns.retain(|c| {
            if !c.alive {
                let st = c.session.stats();
                eprintln!(
                    "vrpn: {} closed: messages={} rejected={} unknown_type={} unknown_sender={} udp_sent={}",
                    c.peer, st.messages, st.rejected, st.unknown_type, st.unknown_sender, c.udp_sent
                );
            }
            c.alive
        });
        Ok(())
    }

    fn emit(&mut self, now: Duration) {
        let time = VrpnTime::from_duration(now);
        for c in &mut self.conns {
            if !c.session.is_established() {
                continue;
            }
            for (name, _, pos, quat) in BODIES {
                let r = PosQuat {
                    sensor: 0,
                    pos,
                    quat,
                };
                // Backpressure means the client is not reading: drop this pose, keep newer.
                let _ = c.session.send_pos_quat(time, name, r);
            }
            c.pump(&self.udp_out);
        }
    }
}

impl VrpnConn {
    fn pump(&mut self, udp_out: &UdpSocket) {
        let mut buf = [0u8; 8192];
        loop {
            match self.stream.read(&mut buf) {
                Ok(0) => {
                    self.alive = false;
                    break;
                }
                Ok(n) => {
                    let bytes = buf.get(..n).unwrap_or(&[]);
                    if let Some((path, cap)) = self.capture.as_mut() {
                        let room = MAX_CAPTURE_BYTES.saturating_sub(cap.len());
                        cap.extend_from_slice(bytes.get(..room.min(n)).unwrap_or(&[]));
                        if let Err(e) = std::fs::write(&*path, &*cap) {
                            eprintln!("vrpn: capture to {}: {e}", path.display());
                        }
                    }
                    if let Err(e) = self.session.handle_bytes(bytes) {
                        eprintln!("vrpn: {}: {e}", self.peer);
                        self.alive = false;
                        break;
                    }
                }
                Err(e) if e.kind() == ErrorKind::WouldBlock => break,
                Err(_) => {
                    self.alive = false;
                    break;
                }
            }
        }
        while let Some(ev) = self.session.poll_event() {
            if let mocap::vrpn::VrpnEvent::Connected { .. } = ev {
                eprintln!("vrpn: {} cookie ok", self.peer);
            }
        }
        while let Some(t) = self.session.poll_transmit() {
            match t.channel {
                Channel::Tcp => self.pending.extend_from_slice(&t.bytes),
                Channel::Udp => {
                    // The peer's UDP port, on the IP its TCP stream comes from (not the host it
                    // named), so the emitter only sends where it is already talking.
                    if let Some((_, port)) = self.session.peer_udp() {
                        if udp_out
                            .send_to(&t.bytes, SocketAddr::new(self.peer.ip(), port))
                            .is_ok()
                        {
                            self.udp_sent += 1;
                        }
                    }
                }
            }
        }
        if self.pending.len() > MAX_PENDING_BYTES {
            self.alive = false;
            return;
        }
        while !self.pending.is_empty() {
            match self.stream.write(&self.pending) {
                Ok(0) => {
                    self.alive = false;
                    break;
                }
                Ok(n) => {
                    self.pending.drain(..n);
                }
                Err(e) if e.kind() == ErrorKind::WouldBlock => break,
                Err(_) => {
                    self.alive = false;
                    break;
                }
            }
        }
    }
}

fn main() -> Result<()> {
    let args = parse_args()?;
    let mut natnet = match args.natnet {
        Some(addr) => Some(NatNetEmitter::new(
            addr,
            args.natnet_data_port.unwrap_or(natnet::DATA_PORT),
            args.natnet_version,
        )?),
        None => None,
    };
    let mut vrpn = match args.vrpn {
        Some(addr) => Some(VrpnEmitter::new(
            addr,
            args.vrpn_capture.clone(),
            args.vrpn_udp,
        )?),
        None => None,
    };
    let start = Instant::now();
    let period = Duration::from_secs_f64(1.0 / args.rate_hz);
    let mut next = Duration::ZERO;
    let mut frame = 0i32;
    eprintln!("ready");
    while start.elapsed() < args.duration {
        let now = start.elapsed();
        if let Some(n) = natnet.as_mut() {
            n.poll(now)?;
        }
        if let Some(v) = vrpn.as_mut() {
            v.poll()?;
        }
        if now >= next {
            next = now + period;
            frame = frame.wrapping_add(1);
            if let Some(n) = natnet.as_mut() {
                n.emit(frame, now)?;
            }
            if let Some(v) = vrpn.as_mut() {
                v.emit(now);
            }
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    Ok(())
}
