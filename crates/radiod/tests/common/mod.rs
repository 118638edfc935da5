//! Test plumbing shared by the gRPC API tests: start radiod's server over a simulated fleet on
//! `127.0.0.1:0` in a real-time runtime, connect tonic clients (optionally with a token and
//! TLS), take leases, wait for states.
//!
//! Why a runtime of its own: tonic and a paused clock do not mix, and a test file shares one
//! server between its tests (starting four simulated Crazyflies takes a few seconds), while
//! each `#[tokio::test]` has its own runtime that ends with the test. So [`shared`] starts the
//! server once, on a background multi-thread runtime that lives as long as the test binary;
//! each test connects its own channel from its own runtime.
//!
//! A test that needs a server of its own (another simulated world, or load that must not reach
//! the shared one) starts it with [`start`] on its own runtime, or with [`start_own`] on a
//! runtime thread of its own, and stops it.
//!
//! Tests that share a server must not step on each other: give each test its own Crazyflie
//! (by name) and never target `all` with a state-changing call there.
#![allow(dead_code, unreachable_pub)]

use std::net::SocketAddr;
use std::sync::{Arc, OnceLock};
use std::time::Duration;

use radiod::config::Config;
use radiod::daemon::{Daemon, DaemonOptions};
use radiod::fleet::SessionState;
use radiod::server::{serve, Api, ServeOptions};
use radiod_api::v1 as pb;
use tokio_util::sync::CancellationToken;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint, ServerTlsConfig};

/// How to start a test server.
#[derive(Debug, Clone)]
pub struct ServerOptions {
    /// Simulated Crazyflies (`cf1..cfN`, `Config::sim(n)`).
    pub cfs: usize,
    /// A bearer token every call must carry.
    pub token: Option<String>,
    /// Serve TLS with a certificate for `localhost` signed by a fresh [`TestCa`]; clients
    /// from [`TestServer::channel`] trust that CA.
    pub tls: bool,
    /// Start recording at startup.
    pub record: bool,
    /// Wait (up to 30 s) until every Crazyflie is Ready, and for their first poses, before
    /// returning; off for a fleet that is not meant to connect.
    pub ready: bool,
    /// Edit the config before the daemon starts (groups, geofence, …).
    pub configure: fn(&mut Config),
    /// Edit the daemon's options (the simulated world: UWB, seed, …).
    pub daemon: fn(&mut DaemonOptions),
    /// The server's limits (`[daemon.limits]`).
    pub limits: radiod::config::ServerLimits,
    /// Serve the cflib gateway too (`[gateway]`, on free loopback ports: `TestServer::gateway_base`).
    pub gateway: bool,
}

impl Default for ServerOptions {
    fn default() -> Self {
        ServerOptions {
            cfs: 4,
            token: None,
            tls: false,
            record: false,
            ready: true,
            configure: |_| {},
            daemon: |_| {},
            limits: Default::default(),
            gateway: false,
        }
    }
}

/// A running server. Dropping it does not stop it (a shared one lives as long as the binary);
/// call [`TestServer::stop`] for one of your own.
#[derive(Debug)]
pub struct TestServer {
    pub addr: SocketAddr,
    pub api: Api,
    pub token: Option<String>,
    /// PEM of the CA that signed the server's certificate, when serving TLS.
    pub ca_pem: Option<String>,
    pub shutdown: CancellationToken,
    /// Holds the recording and TOC-cache directories.
    pub dir: Arc<tempfile::TempDir>,
    /// The gateway's first port, when it serves one.
    pub gateway_base: Option<u16>,
}

/// A loopback UDP port from which `n` in a row are free now.
pub fn free_udp_base(n: u16) -> u16 {
    for _ in 0..50 {
        let probe = std::net::UdpSocket::bind("127.0.0.1:0").expect("bind");
        let base = probe.local_addr().expect("addr").port();
        drop(probe);
        if base.checked_add(n).is_none() {
            continue;
        }
        let all: Vec<_> = (0..n)
            .map(|i| std::net::UdpSocket::bind(("127.0.0.1", base + i)))
            .collect();
        if all.iter().all(Result::is_ok) {
            return base;
        }
    }
    panic!("no {n} free UDP ports in a row");
}

/// Start a server on the current runtime (which must be a real-time multi-thread one).
pub async fn start(options: ServerOptions) -> TestServer {
    let ca = options.tls.then(TestCa::new);
    let dir = tempfile::tempdir().expect("tempdir");
    let mut config = Config::sim(options.cfs);
    config.daemon.recording_dir = dir.path().join("rec");
    config.daemon.toc_cache_dir = Some(dir.path().join("toc"));
    (options.configure)(&mut config);
    // Room for Crazyflies added at run time too.
    let gateway_base = options
        .gateway
        .then(|| free_udp_base(options.cfs as u16 + 4));
    if let Some(base) = gateway_base {
        config.gateway.enabled = true;
        config.gateway.base_port = base;
    }
    let gateway_config = config.gateway.clone();
    let shutdown = CancellationToken::new();
    let mut daemon_options = DaemonOptions {
        record: options.record,
        ..DaemonOptions::default()
    };
    (options.daemon)(&mut daemon_options);
    let daemon = Daemon::start(config, daemon_options, shutdown.clone())
        .await
        .expect("daemon starts");
    if options.ready {
        let states = daemon.wait_started(Duration::from_secs(30)).await;
        assert!(
            states.values().all(|s| *s == SessionState::Ready),
            "every simulated Crazyflie is ready: {states:?}"
        );
    }
    let api = Api::new(Arc::new(daemon));
    if gateway_base.is_some() {
        let g = radiod::gateway::start(&api, &gateway_config, &shutdown)
            .await
            .expect("the gateway starts");
        api.set_gateway(g);
    }
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .expect("bind");
    let addr = listener.local_addr().expect("local addr");
    let serve_options = ServeOptions {
        listen: addr,
        tls: ca.as_ref().map(TestCa::server_tls),
        token: options.token.clone(),
        limits: options.limits.clone(),
    };
    let served = api.clone();
    let token = shutdown.clone();
    tokio::spawn(async move {
        if let Err(e) = serve(served, serve_options, listener, token).await {
            eprintln!("test server stopped: {e}");
        }
    });
    let server = TestServer {
        addr,
        api,
        token: options.token,
        ca_pem: ca.map(|c| c.ca_pem),
        shutdown,
        dir: Arc::new(dir),
        gateway_base,
    };
    if options.ready {
        // Poses arrive at 100 Hz; give every session a fresh one before the first takeoff.
        tokio::time::sleep(Duration::from_millis(300)).await;
    }
    server
}

/// The runtime a server of [`shared`] or [`start_own`] runs on: real time, two workers.
fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .expect("runtime")
}

/// One server per test binary, started on first use with `options` (later calls' options
/// are ignored) on a runtime that outlives every test.
pub fn shared(options: fn() -> ServerOptions) -> &'static TestServer {
    static SERVER: OnceLock<(tokio::runtime::Runtime, TestServer)> = OnceLock::new();
    let (_, s) = SERVER.get_or_init(|| {
        // Built on a thread of its own: a test's runtime cannot block on another runtime.
        std::thread::spawn(move || {
            let rt = runtime();
            let opts = options();
            let server = rt.block_on(start(opts));
            (rt, server)
        })
        .join()
        .expect("server thread")
    });
    s
}

/// A server of a test's own on a runtime thread of its own, as [`shared`] runs one: the
/// test's runtime does none of its work, and [`OwnServer::stop`] ends that runtime, and with
/// it every task of the daemon, before it returns. Derefs to its [`TestServer`].
#[derive(Debug)]
pub struct OwnServer {
    server: TestServer,
    thread: std::thread::JoinHandle<()>,
}

/// Start a server with `options` on a runtime thread of its own (see [`OwnServer`]); blocks
/// until [`start`] has returned there.
pub fn start_own(options: ServerOptions) -> OwnServer {
    let (tx, rx) = std::sync::mpsc::channel();
    let thread = std::thread::Builder::new()
        .name("radiod-test-server".into())
        .spawn(move || {
            runtime().block_on(async move {
                let server = start(options).await;
                let shutdown = server.shutdown.clone();
                tx.send(server).expect("send the server");
                shutdown.cancelled().await;
            });
        })
        .expect("server thread");
    let server = rx
        .recv()
        .expect("the server did not start (see its panic above)");
    OwnServer { server, thread }
}

impl std::ops::Deref for OwnServer {
    type Target = TestServer;

    fn deref(&self) -> &TestServer {
        &self.server
    }
}

impl OwnServer {
    /// Stop the daemon and the server, and wait until their runtime has ended.
    pub fn stop(self) {
        self.server.stop();
        self.thread.join().expect("server thread");
    }
}

/// The config tweak for a real-time fleet whose air must stay quiet: every log block at
/// 10 Hz at most (so `Config::sim(4)`'s 50 Hz `state` block runs at 10 Hz). In real time, a
/// debug build on a busy machine polls each simulated Crazyflie only about 35 times a second
/// (the simulated radio's timing rounds up to tokio's millisecond timer), so 52 Hz of startup
/// log data would fill the vehicles' 200-packet TX queues within seconds, after which they
/// drop request replies and every request times out.
pub fn slow_log_blocks(config: &mut Config) {
    for cf in &mut config.crazyflies {
        for b in &mut cf.log {
            b.period_ms = b.period_ms.max(100);
        }
    }
}

/// Held by a test that must not share the machine's radios and CPU with the other tests of its
/// binary (a real-time simulated fleet misses request deadlines when several tests fly, stream
/// and configure at once on a loaded machine).
pub async fn serial() -> tokio::sync::MutexGuard<'static, ()> {
    static LOCK: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());
    LOCK.lock().await
}

/// Sends `authorization: Bearer <token>` when it has one.
#[derive(Debug, Clone, Default)]
pub struct Bearer(pub Option<tonic::metadata::MetadataValue<tonic::metadata::Ascii>>);

impl Bearer {
    pub fn new(token: Option<&str>) -> Bearer {
        Bearer(token.map(|t| format!("Bearer {t}").parse().expect("ascii token")))
    }
}

impl tonic::service::Interceptor for Bearer {
    fn call(&mut self, mut req: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
        if let Some(v) = &self.0 {
            req.metadata_mut().insert("authorization", v.clone());
        }
        Ok(req)
    }
}

/// A channel with the token interceptor: `FlightClient::new(server.authed().await)`.
pub type Authed = InterceptedService<Channel, Bearer>;

impl TestServer {
    /// A fresh connection (TLS when the server serves it, trusting its CA).
    pub async fn channel(&self) -> Channel {
        self.channel_tuned(|e| e).await
    }

    /// A fresh connection whose endpoint `tune` adjusts first (e.g. small HTTP/2 windows, so
    /// a slow reader's backlog stays in radiod's bounded stream instead of the transport).
    pub async fn channel_tuned(&self, tune: impl FnOnce(Endpoint) -> Endpoint) -> Channel {
        let endpoint = match &self.ca_pem {
            Some(ca) => Endpoint::from_shared(format!("https://localhost:{}", self.addr.port()))
                .expect("endpoint")
                .tls_config(
                    ClientTlsConfig::new()
                        .ca_certificate(Certificate::from_pem(ca))
                        .domain_name("localhost"),
                )
                .expect("tls config"),
            None => Endpoint::from_shared(format!("http://{}", self.addr)).expect("endpoint"),
        };
        tune(endpoint)
            .connect_timeout(Duration::from_secs(5))
            .connect()
            .await
            .expect("connect")
    }

    /// A connection that carries the server's token (if any).
    pub async fn authed(&self) -> Authed {
        InterceptedService::new(self.channel().await, Bearer::new(self.token.as_deref()))
    }

    /// [`TestServer::channel_tuned`] with the server's token.
    pub async fn authed_tuned(&self, tune: impl FnOnce(Endpoint) -> Endpoint) -> Authed {
        InterceptedService::new(
            self.channel_tuned(tune).await,
            Bearer::new(self.token.as_deref()),
        )
    }

    /// A connection that carries no token, or `token`.
    pub async fn with_token(&self, token: Option<&str>) -> Authed {
        InterceptedService::new(self.channel().await, Bearer::new(token))
    }

    pub fn daemon(&self) -> &Daemon {
        &self.api.daemon
    }

    /// A lease on `names` for `holder`, living 60 s (the longest allowed) so a slow test does
    /// not lose it.
    pub async fn lease(&self, names: &[&str], holder: &str) -> String {
        let mut c = pb::lease_client::LeaseClient::new(self.authed().await);
        let r = c
            .acquire_lease(pb::AcquireLeaseRequest {
                target: Some(target(names)),
                holder: holder.to_owned(),
                ttl: Some(prost_types::Duration {
                    seconds: 60,
                    nanos: 0,
                }),
                ..Default::default()
            })
            .await
            .expect("lease acquired");
        r.into_inner().lease.expect("lease info").lease_id
    }

    /// Wait until `name`'s session is in a state `f` accepts; panics after `within`.
    pub async fn wait_state(
        &self,
        name: &str,
        within: Duration,
        f: impl Fn(SessionState) -> bool,
    ) -> SessionState {
        let h = self.api.daemon.session(name).expect("known Crazyflie");
        match tokio::time::timeout(within, h.wait_for(f)).await {
            Ok(s) => s,
            Err(_) => panic!("{name}: still {:?} after {within:?}", h.state()),
        }
    }

    /// Land `name` under `lease` through the Flight API and wait (20 s at most) until its
    /// session is Landed.
    pub async fn land_and_wait(&self, name: &str, lease: &str) {
        let mut f = pb::flight_client::FlightClient::new(self.authed().await);
        f.land(pb::LandRequest {
            target: Some(target(&[name])),
            lease_id: lease.to_owned(),
            ..Default::default()
        })
        .await
        .expect("land accepted");
        self.wait_state(name, Duration::from_secs(20), |s| s == SessionState::Landed)
            .await;
    }

    /// `name`'s true position in the simulated world, z up (world frame), metres.
    pub fn truth_world(&self, name: &str) -> [f64; 3] {
        let k: usize = name
            .trim_start_matches("cf")
            .parse()
            .expect("a cfN name for a simulated vehicle");
        let w = radiod::sim_fleet::world::lock(self.api.daemon.sim_world().expect("sim world"));
        let p = w
            .fleet()
            .world()
            .truth(k - 1)
            .expect("vehicle")
            .body
            .position_ned_m;
        [p.x, -p.y, -p.z]
    }

    /// The simulated vehicle's true velocity, world z-up (m/s).
    pub fn truth_velocity_world(&self, name: &str) -> [f64; 3] {
        let k: usize = name
            .trim_start_matches("cf")
            .parse()
            .expect("a cfN name for a simulated vehicle");
        let w = radiod::sim_fleet::world::lock(self.api.daemon.sim_world().expect("sim world"));
        let v = w
            .fleet()
            .world()
            .truth(k - 1)
            .expect("vehicle")
            .velocity_ned_m_s;
        [v.x, -v.y, -v.z]
    }

    /// Stop a server of your own (not a shared one).
    pub fn stop(&self) {
        self.shutdown.cancel();
    }
}

/// A Target naming `names`.
pub fn target(names: &[&str]) -> pb::Target {
    pb::Target {
        selector: Some(pb::target::Selector::Names(pb::CfNames {
            names: names.iter().map(|s| (*s).to_owned()).collect(),
        })),
    }
}

/// A Target for a group.
pub fn group(g: &str) -> pb::Target {
    pb::Target {
        selector: Some(pb::target::Selector::Group(g.to_owned())),
    }
}

/// The Target `all`.
pub fn all() -> pb::Target {
    pb::Target {
        selector: Some(pb::target::Selector::All(true)),
    }
}

pub fn vec3(x: f64, y: f64, z: f64) -> pb::Vector3 {
    pb::Vector3 { x, y, z }
}

/// The geofence the server reports (GetGeofence).
pub async fn geofence(f: &mut pb::flight_client::FlightClient<Authed>) -> pb::Geofence {
    f.get_geofence(pb::GetGeofenceRequest {})
        .await
        .unwrap()
        .into_inner()
        .geofence
        .unwrap()
}

/// The status code of a failed call (panics on success, naming `what`).
pub fn code<T: std::fmt::Debug>(r: Result<T, tonic::Status>, what: &str) -> tonic::Code {
    match r {
        Ok(v) => panic!("{what}: expected an error, got {v:?}"),
        Err(s) => s.code(),
    }
}

/// The status of a failed call (panics on success).
pub fn status<T: std::fmt::Debug>(r: Result<T, tonic::Status>, what: &str) -> tonic::Status {
    match r {
        Ok(v) => panic!("{what}: expected an error, got {v:?}"),
        Err(s) => s,
    }
}

/// A test certificate authority and a server certificate it signed for `localhost` and
/// `127.0.0.1`.
#[derive(Debug)]
pub struct TestCa {
    pub ca_pem: String,
    pub cert_pem: String,
    pub key_pem: String,
}

impl TestCa {
    pub fn new() -> TestCa {
        use rcgen::{BasicConstraints, CertificateParams, IsCa, KeyPair};
        let ca_key = KeyPair::generate().expect("ca key");
        let mut ca_params = CertificateParams::new(Vec::<String>::new()).expect("ca params");
        ca_params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
        ca_params
            .distinguished_name
            .push(rcgen::DnType::CommonName, "radiod test CA");
        let ca = ca_params.self_signed(&ca_key).expect("ca cert");
        let key = KeyPair::generate().expect("server key");
        let params = CertificateParams::new(vec!["localhost".to_owned(), "127.0.0.1".to_owned()])
            .expect("server params");
        let cert = params.signed_by(&key, &ca, &ca_key).expect("server cert");
        TestCa {
            ca_pem: ca.pem(),
            cert_pem: cert.pem(),
            key_pem: key.serialize_pem(),
        }
    }

    pub fn server_tls(&self) -> ServerTlsConfig {
        ServerTlsConfig::new().identity(tonic::transport::Identity::from_pem(
            &self.cert_pem,
            &self.key_pem,
        ))
    }

    /// Write the certificate and key as PEM files in `dir` (for the binary's flags).
    pub fn write(&self, dir: &std::path::Path) -> (std::path::PathBuf, std::path::PathBuf) {
        let c = dir.join("server.pem");
        let k = dir.join("server.key");
        std::fs::write(&c, &self.cert_pem).expect("write cert");
        std::fs::write(&k, &self.key_pem).expect("write key");
        (c, k)
    }
}
