//! The gRPC server: every `radiod.v1` service over one [`Daemon`], plus the standard health
//! service and server reflection, v1 and v1alpha (so grpcurl, Postman, evans and Python's
//! `grpcio-reflection` work without the proto).
//!
//! - [`ServeOptions::from_config`] decides whether radiod may listen where it was asked:
//!   loopback is always allowed; any other address needs TLS and a token, else radiod refuses
//!   to start and says why.
//! - [`run`] starts the daemon, serves until `shutdown`, then stops the daemon (finishing the
//!   recording).
//! - Each service lives in its own module and holds an [`Api`], the shared state.
//!
//! # Invariants
//! - Requests are validated here, at the boundary: a NaN, an unknown name, a missing field is
//!   a status with a message, never a panic and never a value passed on.
//! - Streams are bounded drop-oldest buffers ([`stream`]); a slow client never slows a radio.
//! - The auth interceptor wraps every radiod service; health and reflection stay open.

// tonic's own API returns `Status` by value everywhere; boxing it here would only add a
// conversion at every `?`.
#![allow(clippy::result_large_err)]

pub mod auth;
pub mod computation;
pub mod console;
pub mod controller;
pub mod convert;
pub mod fault;
pub mod fleet;
pub mod flight;
pub mod lease;
pub mod limits;
pub mod log;
pub mod network;
pub mod params;
pub mod recording;
pub mod stream;
pub mod telemetry;

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;

use radiod_api::v1 as pb;
use tokio_util::sync::CancellationToken;

use crate::config::{Config, DaemonConfig, ServerLimits};
use crate::daemon::{Daemon, DaemonOptions, StartError};

pub use self::auth::Auth;

/// Why radiod will not serve.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error(
        "refusing to listen on {0} without TLS: a non-loopback address exposes control of the \
         fleet to the network; give --tls-cert and --tls-key (or daemon.tls_cert/tls_key), or \
         listen on 127.0.0.1"
    )]
    RemoteWithoutTls(SocketAddr),
    #[error(
        "refusing to listen on {0} without a token: on a non-loopback address every client \
         must authenticate; give --token (or daemon.token, or RADIOD_TOKEN)"
    )]
    RemoteWithoutToken(SocketAddr),
    #[error("cannot read {}: {message}", path.display())]
    Tls { path: PathBuf, message: String },
    #[error(transparent)]
    Start(#[from] StartError),
    #[error(transparent)]
    Gateway(#[from] crate::gateway::GatewayError),
    #[error(transparent)]
    Federation(#[from] crate::federation::FederationError),
    #[error("the gRPC server failed: {0}")]
    Transport(#[from] tonic::transport::Error),
    /// The embedded descriptor sets did not decode (a build fault, not a lab's).
    #[error("server reflection: {0}")]
    Reflection(#[from] tonic_reflection::server::Error),
}

/// Where and how to serve.
#[derive(Debug, Clone)]
pub struct ServeOptions {
    pub listen: SocketAddr,
    pub tls: Option<tonic::transport::ServerTlsConfig>,
    pub token: Option<String>,
    /// Connections, streams, message sizes, keep-alive (`[daemon.limits]`).
    pub limits: ServerLimits,
}

impl ServeOptions {
    /// The options `daemon` asks for, if they are safe (module docs).
    pub fn from_config(daemon: &DaemonConfig) -> Result<ServeOptions, ServeError> {
        let tls = match (&daemon.tls_cert, &daemon.tls_key) {
            (Some(c), Some(k)) => {
                let read = |p: &PathBuf| {
                    std::fs::read(p).map_err(|e| ServeError::Tls {
                        path: p.clone(),
                        message: e.to_string(),
                    })
                };
                let id = tonic::transport::Identity::from_pem(read(c)?, read(k)?);
                Some(tonic::transport::ServerTlsConfig::new().identity(id))
            }
            _ => None,
        };
        let token = daemon.token.clone().filter(|t| !t.is_empty());
        if !daemon.listen.ip().is_loopback() {
            if tls.is_none() {
                return Err(ServeError::RemoteWithoutTls(daemon.listen));
            }
            if token.is_none() {
                return Err(ServeError::RemoteWithoutToken(daemon.listen));
            }
        }
        Ok(ServeOptions {
            listen: daemon.listen,
            tls,
            token,
            limits: daemon.limits.clone(),
        })
    }
}

/// What every service holds. Cheap to clone.
#[derive(Debug, Clone)]
pub struct Api {
    pub daemon: Arc<Daemon>,
    pub leases: lease::Leases,
    /// The server-stream caps every streaming handler takes a permit from.
    pub streams: limits::StreamLimits,
    /// The cflib gateway's ports, once it has started (empty when `[gateway]` is off).
    pub gateway: Arc<std::sync::OnceLock<crate::gateway::Gateway>>,
    /// The latest on-board estimate of each Crazyflie, kept by the Telemetry service's
    /// collector and read by its streams and by federation's publisher.
    pub estimates: telemetry::Estimates,
    /// The federated fleet, once federation has started (unset when `[federation]` is off).
    pub federation: Arc<std::sync::OnceLock<crate::federation::Federation>>,
}

impl Api {
    pub fn new(daemon: Arc<Daemon>) -> Api {
        Api {
            daemon,
            leases: lease::Leases::default(),
            streams: limits::StreamLimits::default(),
            gateway: Arc::default(),
            estimates: Arc::default(),
            federation: Arc::default(),
        }
    }

    /// The federation started for this API; a second one is ignored.
    pub fn set_federation(&self, f: crate::federation::Federation) {
        let _ = self.federation.set(f);
    }

    /// FAILED_PRECONDITION when another host claims one of `names` too (takeoff, leases).
    pub fn check_unclaimed(&self, names: &[String]) -> Result<(), tonic::Status> {
        match self.federation.get() {
            Some(f) => f.check_unclaimed(names),
            None => Ok(()),
        }
    }

    /// `name`'s session; for a name another host flies, FAILED_PRECONDITION saying so.
    pub fn session(&self, name: &str) -> Result<crate::fleet::SessionHandle, tonic::Status> {
        self.daemon.session(name).map_err(|e| {
            self.federation
                .get()
                .and_then(|f| f.remote_refusal(name))
                .unwrap_or_else(|| convert::session_status(e))
        })
    }

    /// The gateway started for this API ([`crate::gateway::start`]); a second one is ignored.
    pub fn set_gateway(&self, g: crate::gateway::Gateway) {
        let _ = self.gateway.set(g);
    }

    /// The gateway port of `cf`, if the gateway serves it.
    pub fn gateway_port(&self, cf: &str) -> Option<crate::gateway::GatewayPort> {
        self.gateway.get().and_then(|g| g.port(cf))
    }
}

/// How long a stop waits for the fleet to land before it lets go of the radios (a landing from
/// 2 m at the default 0.3 m/s takes about 7 s, and the unit in `examples/radiod.service` gives
/// the whole stop 30 s).
pub const LAND_ON_STOP: std::time::Duration = std::time::Duration::from_secs(15);

/// Start the daemon from `config` and serve the API on `listener`. When `stop` is cancelled,
/// land every vehicle in the air (at most [`LAND_ON_STOP`], still serving, so clients watch it
/// happen), then cancel `shutdown`; cancelling `shutdown` directly skips the landing. Then stop
/// the daemon (the recording is finished on the way out).
pub async fn run(
    config: Config,
    options: DaemonOptions,
    serve_options: ServeOptions,
    listener: tokio::net::TcpListener,
    stop: CancellationToken,
    shutdown: CancellationToken,
) -> Result<(), ServeError> {
    let daemon = Arc::new(Daemon::start(config, options, shutdown.clone()).await?);
    let local = listener.local_addr().ok();
    tracing::info!(addr = ?local, tls = serve_options.tls.is_some(),
        token = serve_options.token.is_some(), "serving radiod.v1");
    let lander = {
        let daemon = Arc::clone(&daemon);
        let shutdown = shutdown.clone();
        tokio::spawn(async move {
            tokio::select! {
                _ = stop.cancelled() => {}
                _ = shutdown.cancelled() => return,
            }
            tokio::select! {
                left = daemon.land_airborne(LAND_ON_STOP) => {
                    for (cf, state) in left {
                        tracing::warn!(%cf, ?state, "not down when radiod stopped: left to its firmware");
                    }
                }
                _ = shutdown.cancelled() => {}
            }
            shutdown.cancel();
        })
    };
    let api = Api::new(Arc::clone(&daemon));
    let gateway = match crate::gateway::start(&api, &daemon.config().gateway, &shutdown).await {
        Ok(g) => g,
        Err(e) => {
            lander.abort();
            shutdown.cancel();
            daemon.stop().await;
            return Err(e.into());
        }
    };
    for p in gateway.ports() {
        // On stdout, one line per Crazyflie, so a script can read where to connect.
        println!("gateway {} udp://{}", p.cf, p.addr);
    }
    api.set_gateway(gateway);
    match crate::federation::start(&api, &daemon.config().federation, &shutdown).await {
        Ok(Some(f)) => api.set_federation(f),
        Ok(None) => {}
        Err(e) => {
            lander.abort();
            shutdown.cancel();
            daemon.stop().await;
            return Err(e.into());
        }
    }
    let served = serve(api, serve_options, listener, shutdown.clone()).await;
    lander.abort();
    shutdown.cancel();
    if let Some(info) = daemon.stop().await {
        tracing::info!(file = %info.path.display(), "recording saved");
    }
    served
}

/// Server reflection's registry, for both protocol versions radiod serves: `grpc.reflection.v1`
/// (grpcurl, current grpc tools) and `grpc.reflection.v1alpha` (Python's `grpcio-reflection`,
/// older grpcurl, Postman, evans). The two carry the same messages under two package names; each
/// describes every radiod service, health, and both reflection services, so either lists the
/// same set.
fn reflection() -> tonic_reflection::server::Builder<'static> {
    tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(radiod_api::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        // Registered here, not by each build_*: v1 would otherwise list only itself, and
        // v1alpha only itself.
        .include_reflection_service(false)
        .register_encoded_file_descriptor_set(tonic_reflection::pb::v1::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_reflection::pb::v1alpha::FILE_DESCRIPTOR_SET)
}

/// Serve `api` on `listener` until `shutdown`.
pub async fn serve(
    api: Api,
    options: ServeOptions,
    listener: tokio::net::TcpListener,
    shutdown: CancellationToken,
) -> Result<(), ServeError> {
    let auth = Auth::new(options.token.as_deref());
    let limits = options.limits;
    api.streams.set_caps(&limits);
    let (health_reporter, health) = tonic_health::server::health_reporter();
    for name in radiod_api::SERVICE_NAMES {
        health_reporter
            .set_service_status(*name, tonic_health::ServingStatus::Serving)
            .await;
    }
    let reflection_v1 = reflection().build_v1()?;
    let reflection_v1alpha = reflection().build_v1alpha()?;
    let ms = |v: u32| std::time::Duration::from_millis(u64::from(v));
    let mut builder = tonic::transport::Server::builder()
        .max_concurrent_streams(limits.max_http2_streams_per_connection)
        .http2_max_header_list_size(limits.max_header_list_bytes)
        .http2_keepalive_interval(Some(ms(limits.keepalive_interval_ms)))
        .http2_keepalive_timeout(Some(ms(limits.keepalive_timeout_ms)))
        // Dead peers behind a silent network: the kernel's probes end them.
        .tcp_keepalive(Some(ms(limits.keepalive_interval_ms)));
    if let Some(tls) = options.tls {
        builder = builder.tls_config(tls)?;
    }
    let router = builder
        .add_service(health)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha);
    let expiry = api.spawn_expiry();
    let max_request = limits.max_request_bytes as usize;
    // Each radiod service: its size limit, behind the auth interceptor.
    macro_rules! service {
        ($server:ident, $svc:expr) => {
            tonic::service::interceptor::InterceptedService::new(
                $server::new($svc).max_decoding_message_size(max_request),
                auth.clone(),
            )
        };
    }
    use pb::{
        computation_server::ComputationServer, console_server::ConsoleServer,
        controller_server::ControllerServer, fault_server::FaultServer, fleet_server::FleetServer,
        flight_server::FlightServer, lease_server::LeaseServer, log_server::LogServer,
        network_server::NetworkServer, params_server::ParamsServer,
        recording_server::RecordingServer, telemetry_server::TelemetryServer,
    };
    let router = router
        .add_service(service!(FleetServer, fleet::FleetService::new(api.clone())))
        .add_service(service!(LeaseServer, lease::LeaseService::new(api.clone())))
        .add_service(service!(
            FlightServer,
            flight::FlightService::new(api.clone())
        ))
        .add_service(service!(
            ControllerServer,
            controller::ControllerService::new(api.clone())
        ))
        .add_service(service!(
            ComputationServer,
            computation::ComputationService::new(api.clone())
        ))
        .add_service(service!(
            NetworkServer,
            network::NetworkService::new(api.clone())
        ))
        .add_service(service!(
            ParamsServer,
            params::ParamsService::new(api.clone())
        ))
        .add_service(service!(LogServer, log::LogService::new(api.clone())))
        .add_service(service!(
            TelemetryServer,
            telemetry::TelemetryService::new(api.clone())
        ))
        .add_service(service!(
            ConsoleServer,
            console::ConsoleService::new(api.clone())
        ))
        .add_service(service!(
            RecordingServer,
            recording::RecordingService::new(api.clone())
        ))
        .add_service(service!(FaultServer, fault::FaultService::new(api.clone())));
    let incoming = limits::incoming(listener, &limits);
    let token = shutdown.clone();
    router
        .serve_with_incoming_shutdown(incoming, async move { token.cancelled().await })
        .await?;
    expiry.abort();
    health_reporter
        .set_service_status("", tonic_health::ServingStatus::NotServing)
        .await;
    Ok(())
}

#[cfg(test)]
pub(crate) async fn sim_api(n: usize, dir: &std::path::Path) -> Api {
    let mut c = Config::sim(n);
    c.daemon.recording_dir = dir.join("rec");
    c.daemon.toc_cache_dir = Some(dir.join("toc"));
    let d = Daemon::start(c, DaemonOptions::default(), CancellationToken::new())
        .await
        .expect("the simulated daemon starts");
    let states = d.wait_started(std::time::Duration::from_secs(30)).await;
    assert!(
        states
            .values()
            .all(|s| *s == crate::fleet::SessionState::Ready),
        "{states:?}"
    );
    Api::new(Arc::new(d))
}
