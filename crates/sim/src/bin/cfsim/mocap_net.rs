//! cfsim's mocap servers: the IO shell around [`sim::mocap_stream`] and the `mocap` crate's
//! sans-IO NatNet server and VRPN session (std sockets, non-blocking, polled from the main
//! loop).
//!
//! - **NatNet** (`--natnet ADDR`): the command socket on `ADDR` answers NAT_CONNECT
//!   (SERVERINFO: NatNet 4.1, unicast, data port `--natnet-data-port`), NAT_REQUEST_MODELDEF
//!   (`cf1`..`cfN`), keep-alives and requests. Frames go to `<client ip>:<data port>` of
//!   every client that connected (where Motive sends a unicast client's frames, and where
//!   libmotioncapture, the NatNet SDK and radiod listen), until it sends NAT_DISCONNECT.
//! - **VRPN** (`--vrpn ADDR`): one tracker per vehicle, sensor 0. Both connection styles on one
//!   port: a TCP connect (TCP-only clients, radiod) and a UDP "call me back" datagram, which is
//!   answered by connecting to the datagram's source IP at the port it names (never to the
//!   host written inside it). Reports go over TCP.
//!
//! Bounds: at most [`MAX_RX_PER_TURN`] datagrams per socket per loop turn; at most
//! [`MAX_VRPN_CONNECTIONS`] VRPN connections (more are refused); a connection whose unsent
//! bytes pass [`MAX_PENDING_BYTES`] (a client that stopped reading) is closed; a report the
//! session refuses for backpressure is dropped (the next frame supersedes it).

use std::collections::BTreeSet;
use std::io::{ErrorKind, Read, Write};
use std::net::{IpAddr, SocketAddr, TcpListener, TcpStream, UdpSocket};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use anyhow::{Context, Result};
use mocap::natnet::{
    self, ConnectionInfo, ModelDef, NatNetServer, ServerConfig, ServerInfo, Version,
};
use mocap::vrpn::{Channel, LobRequest, SessionConfig, VrpnEvent, VrpnSession, VrpnTime};
use sim::mocap_stream::{StreamFrame, NATNET_CLOCK_HZ};

const MAX_RX_PER_TURN: usize = 64;
const MAX_VRPN_CONNECTIONS: usize = 8;
const MAX_PENDING_BYTES: usize = 1 << 20;
/// How long a callback connect may block the loop (loopback and lab LANs answer at once).
const CALLBACK_TIMEOUT: Duration = Duration::from_millis(500);

/// The NatNet server.
pub(crate) struct NatNetOut {
    sock: UdpSocket,
    data_sock: UdpSocket,
    server: NatNetServer,
    data_port: u16,
    clients: BTreeSet<IpAddr>,
    bad_commands: u64,
}

impl NatNetOut {
    pub(crate) fn bind(addr: SocketAddr, data_port: u16, models: ModelDef) -> Result<Self> {
        let sock = UdpSocket::bind(addr).with_context(|| format!("binding NatNet {addr}"))?;
        sock.set_nonblocking(true)?;
        let data_sock = UdpSocket::bind(SocketAddr::new(addr.ip(), 0))?;
        data_sock.set_nonblocking(true)?;
        let info = ServerInfo {
            app_name: "cfsim".into(),
            app_version: [0, 1, 0, 0],
            natnet_version: Version::V4_1,
            connection: Some(ConnectionInfo {
                clock_frequency: NATNET_CLOCK_HZ,
                data_port,
                multicast: false,
                multicast_group: natnet::DEFAULT_MULTICAST_GROUP,
            }),
        };
        let server = NatNetServer::new(
            ServerConfig {
                info,
                // Clients that never send keep-alives (libmotioncapture) keep their frames for
                // a long flight; NAT_DISCONNECT ends a subscription at once.
                client_timeout: Duration::from_secs(3600),
                max_clients: 16,
            },
            models,
        );
        Ok(Self {
            sock,
            data_sock,
            server,
            data_port,
            clients: BTreeSet::new(),
            bad_commands: 0,
        })
    }

    /// Commands received since the last turn, and their replies.
    pub(crate) fn poll(&mut self, now: Duration) {
        let mut buf = [0u8; natnet::MAX_PACKET];
        for _ in 0..MAX_RX_PER_TURN {
            match self.sock.recv_from(&mut buf) {
                Ok((n, from)) => {
                    let bytes = buf.get(..n).unwrap_or(&[]);
                    match self.server.handle_command(now, from, bytes) {
                        Ok(()) => {
                            if self.clients.insert(from.ip()) {
                                eprintln!("cfsim: natnet client {from}");
                            }
                        }
                        Err(e) => {
                            self.bad_commands += 1;
                            eprintln!("cfsim: natnet: bad command from {from}: {e}");
                        }
                    }
                }
                Err(e) if e.kind() == ErrorKind::WouldBlock => break,
                // ICMP errors from clients that went away, and the like.
                Err(_) => break,
            }
        }
        while let Some((to, bytes)) = self.server.poll_transmit() {
            let _ = self.sock.send_to(&bytes, to);
        }
    }

    pub(crate) fn emit(&mut self, frame: &StreamFrame<'_>, now: Duration) -> Result<()> {
        let bytes = self.server.encode_frame(&frame.natnet())?;
        let ips: BTreeSet<IpAddr> = self
            .server
            .unicast_subscribers(now)
            .iter()
            .map(SocketAddr::ip)
            .collect();
        for ip in ips {
            // A client that went away is not the server's problem.
            let _ = self
                .data_sock
                .send_to(&bytes, SocketAddr::new(ip, self.data_port));
        }
        Ok(())
    }

    pub(crate) fn bad_commands(&self) -> u64 {
        self.bad_commands
    }
}

struct VrpnConn {
    stream: TcpStream,
    peer: SocketAddr,
    session: VrpnSession,
    pending: Vec<u8>,
    alive: bool,
}

/// The VRPN server.
pub(crate) struct VrpnOut {
    listener: TcpListener,
    lob_sock: UdpSocket,
    trackers: Vec<String>,
    conns: Vec<VrpnConn>,
}

impl VrpnOut {
    pub(crate) fn bind(addr: SocketAddr, trackers: Vec<String>) -> Result<Self> {
        let listener =
            TcpListener::bind(addr).with_context(|| format!("binding VRPN TCP {addr}"))?;
        listener.set_nonblocking(true)?;
        let lob_sock = UdpSocket::bind(listener.local_addr()?)
            .with_context(|| format!("binding VRPN UDP {addr}"))?;
        lob_sock.set_nonblocking(true)?;
        Ok(Self {
            listener,
            lob_sock,
            trackers,
            conns: Vec::new(),
        })
    }

    fn add(&mut self, stream: TcpStream, peer: SocketAddr, how: &str) {
        if self.conns.len() >= MAX_VRPN_CONNECTIONS {
            eprintln!("cfsim: vrpn: refusing {peer}: too many connections");
            return;
        }
        if stream.set_nonblocking(true).is_err() {
            return;
        }
        let _ = stream.set_nodelay(true);
        eprintln!("cfsim: vrpn: {how} {peer}");
        self.conns.push(VrpnConn {
            stream,
            peer,
            session: VrpnSession::new(SessionConfig::server(self.trackers.iter().cloned())),
            pending: Vec::new(),
            alive: true,
        });
    }

    pub(crate) fn poll(&mut self) {
        for _ in 0..MAX_RX_PER_TURN {
            match self.listener.accept() {
                Ok((s, peer)) => self.add(s, peer, "accepted"),
                Err(_) => break,
            }
        }
        let mut buf = [0u8; 2048];
        for _ in 0..MAX_RX_PER_TURN {
            let (n, from) = match self.lob_sock.recv_from(&mut buf) {
                Ok(r) => r,
                Err(_) => break,
            };
            match LobRequest::decode(buf.get(..n).unwrap_or(&[])) {
                Ok(lob) => {
                    let target = SocketAddr::new(from.ip(), lob.port);
                    // Clients repeat the datagram until called back: once is enough.
                    if self.conns.iter().any(|c| c.peer == target) {
                        continue;
                    }
                    match TcpStream::connect_timeout(&target, CALLBACK_TIMEOUT) {
                        Ok(s) => self.add(s, target, "called back"),
                        Err(e) => eprintln!("cfsim: vrpn: callback to {target} failed: {e}"),
                    }
                }
                Err(e) => eprintln!("cfsim: vrpn: bad datagram from {from}: {e}"),
            }
        }
        for c in &mut self.conns {
            c.pump();
        }
        self.conns.retain(|c| {
            if !c.alive {
                let st = c.session.stats();
                eprintln!(
                    "cfsim: vrpn: {} closed: messages={} rejected={} unknown_type={}",
                    c.peer, st.messages, st.rejected, st.unknown_type
                );
            }
            c.alive
        });
    }

    pub(crate) fn emit(&mut self, frame: &StreamFrame<'_>) {
        // VRPN stamps reports with the server's wall clock.
        let time = VrpnTime::from_duration(
            SystemTime::now()
                .duration_since(UNIX_EPOCH)
                .unwrap_or_default(),
        );
        for c in &mut self.conns {
            if !c.session.is_established() {
                continue;
            }
            for (name, report) in frame.vrpn_reports() {
                // Refused only for backpressure: drop it, the next frame supersedes it.
                let _ = c.session.send_pos_quat(time, name, report);
            }
            c.pump();
        }
    }
}

impl VrpnConn {
    fn pump(&mut self) {
        let mut buf = [0u8; 8192];
        loop {
            match self.stream.read(&mut buf) {
                Ok(0) => {
                    self.alive = false;
                    break;
                }
                Ok(n) => {
                    if let Err(e) = self.session.handle_bytes(buf.get(..n).unwrap_or(&[])) {
                        eprintln!("cfsim: vrpn: {}: {e}", self.peer);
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
            if let VrpnEvent::Connected { .. } = ev {
                eprintln!("cfsim: vrpn: {} cookie ok", self.peer);
            }
        }
        while let Some(t) = self.session.poll_transmit() {
            // No UDP reports (prefer_udp is off): everything goes over the stream.
            if t.channel == Channel::Tcp {
                self.pending.extend_from_slice(&t.bytes);
            }
        }
        if self.pending.len() > MAX_PENDING_BYTES {
            eprintln!("cfsim: vrpn: {} stopped reading; closing", self.peer);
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
                    self.pending.drain(..n.min(self.pending.len()));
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
