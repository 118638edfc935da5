//! The server's bounds on what clients can make it hold (`[daemon.limits]`,
//! [`ServerLimits`]): connections, server streams per connection and in total. The HTTP/2
//! settings, keep-alive and message sizes are tonic's own (set in [`super::serve`]); this module
//! holds the two counts tonic has no notion of, and the one timeout hyper lacks: a connection
//! that never completes its handshake.
//!
//! - **Connections**: [`incoming`] holds one permit of a `max_connections` semaphore per
//!   accepted TCP connection, released when hyper drops it. A connection over the cap is
//!   accepted and closed at once (the client sees the connection reset: UNAVAILABLE).
//! - **Handshake**: a connection whose first [`HANDSHAKE_BYTES`] have not arrived within
//!   `handshake_timeout_ms` fails its next read, and hyper closes it. Afterwards HTTP/2 PINGs
//!   (tonic's keep-alive) close a connection whose peer stops answering.
//! - **Streams**: every streaming handler (server streams, `KeepAlive` both ways, the
//!   client stream `StreamSetpoints`) takes a [`StreamPermit`] from [`StreamLimits::acquire`]
//!   before it starts. A response stream holds it until tonic drops the stream (the client
//!   cancelled, or went away); `StreamSetpoints` holds it until the call returns. Over either
//!   cap the call is RESOURCE_EXHAUSTED and nothing is started.

use std::collections::HashMap;
use std::future::Future;
use std::io;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::{Arc, Mutex, PoisonError};
use std::task::{Context, Poll};
use std::time::Duration;

use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tokio::time::Sleep;
use tokio_stream::{Stream, StreamExt};
use tonic::transport::server::{Connected, TcpConnectInfo};
use tonic::Status;

use crate::config::ServerLimits;

/// The bytes a connection must send within the handshake timeout: the length of the HTTP/2
/// client preface (`PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n`). Under TLS they are the start of the
/// TLS handshake instead, which is as good a sign of a live client.
pub const HANDSHAKE_BYTES: usize = 24;

#[derive(Debug, Default)]
struct Counts {
    /// The caps: `max_streams_per_connection`, `max_streams_total`.
    per_connection_cap: u32,
    total_cap: u32,
    total: u32,
    /// Open streams per connection (by peer address); entries at zero are removed, so the map
    /// holds at most `max_streams_total` entries.
    per_connection: HashMap<Option<SocketAddr>, u32>,
}

/// The server-stream counts, shared by every handler and by every clone (an `Api` cloned
/// before [`super::serve`] sets the caps counts the server's streams).
#[derive(Debug, Clone)]
pub struct StreamLimits {
    counts: Arc<Mutex<Counts>>,
}

impl Default for StreamLimits {
    fn default() -> Self {
        StreamLimits::new(&ServerLimits::default())
    }
}

impl StreamLimits {
    /// Counts against `limits`' stream caps.
    pub fn new(limits: &ServerLimits) -> StreamLimits {
        let s = StreamLimits {
            counts: Arc::default(),
        };
        s.set_caps(limits);
        s
    }

    /// Count against `limits`' caps from now on (streams already open keep their places).
    pub fn set_caps(&self, limits: &ServerLimits) {
        let mut c = self.lock();
        c.per_connection_cap = limits.max_streams_per_connection;
        c.total_cap = limits.max_streams_total;
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Counts> {
        self.counts.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// A permit for one more server stream from the connection at `peer` (`None` when the
    /// transport gives no address: those calls share one count). RESOURCE_EXHAUSTED, saying
    /// which cap, when either is reached.
    pub fn acquire(&self, peer: Option<SocketAddr>) -> Result<StreamPermit, Status> {
        let mut c = self.lock();
        if c.total >= c.total_cap {
            return Err(Status::resource_exhausted(format!(
                "radiod holds {} server streams, its limit (daemon.limits.max_streams_total); \
                 close one first",
                c.total
            )));
        }
        // Looked up, not inserted, before the check: a refused call adds no entry.
        let mine = c.per_connection.get(&peer).copied().unwrap_or(0);
        if mine >= c.per_connection_cap {
            return Err(Status::resource_exhausted(format!(
                "this connection holds {mine} server streams, the limit per connection \
                 (daemon.limits.max_streams_per_connection); close one first"
            )));
        }
        *c.per_connection.entry(peer).or_insert(0) += 1;
        c.total += 1;
        Ok(StreamPermit {
            peer,
            counts: Arc::clone(&self.counts),
        })
    }

    /// Server streams open now (for tests and stats).
    pub fn open(&self) -> u32 {
        self.lock().total
    }
}

/// One open server stream; dropping it frees its place.
#[derive(Debug)]
pub struct StreamPermit {
    peer: Option<SocketAddr>,
    counts: Arc<Mutex<Counts>>,
}

impl Drop for StreamPermit {
    fn drop(&mut self) {
        let mut c = self.counts.lock().unwrap_or_else(PoisonError::into_inner);
        c.total = c.total.saturating_sub(1);
        if let Some(n) = c.per_connection.get_mut(&self.peer) {
            *n = n.saturating_sub(1);
            if *n == 0 {
                c.per_connection.remove(&self.peer);
            }
        }
    }
}

/// An accepted connection: its place under `max_connections`, and its handshake deadline.
#[derive(Debug)]
pub struct Guarded<IO> {
    inner: IO,
    _permit: OwnedSemaphorePermit,
    /// Bytes still expected before the deadline is lifted.
    handshake_left: usize,
    deadline: Option<Pin<Box<Sleep>>>,
}

impl<IO> Guarded<IO> {
    fn new(inner: IO, permit: OwnedSemaphorePermit, handshake_timeout: Duration) -> Self {
        Guarded {
            inner,
            _permit: permit,
            handshake_left: HANDSHAKE_BYTES,
            deadline: Some(Box::pin(tokio::time::sleep(handshake_timeout))),
        }
    }
}

impl<IO: AsyncRead + Unpin> AsyncRead for Guarded<IO> {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        let this = &mut *self;
        if let Some(d) = &mut this.deadline {
            if d.as_mut().poll(cx).is_ready() {
                return Poll::Ready(Err(io::Error::new(
                    io::ErrorKind::TimedOut,
                    "no handshake within daemon.limits.handshake_timeout_ms",
                )));
            }
        }
        let before = buf.filled().len();
        let r = Pin::new(&mut this.inner).poll_read(cx, buf);
        if this.deadline.is_some() {
            let got = buf.filled().len() - before;
            this.handshake_left = this.handshake_left.saturating_sub(got);
            if this.handshake_left == 0 {
                this.deadline = None;
            }
        }
        r
    }
}

impl<IO: AsyncWrite + Unpin> AsyncWrite for Guarded<IO> {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.inner).poll_write(cx, buf)
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_shutdown(cx)
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.inner).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.inner.is_write_vectored()
    }
}

impl Connected for Guarded<TcpStream> {
    type ConnectInfo = TcpConnectInfo;

    fn connect_info(&self) -> Self::ConnectInfo {
        self.inner.connect_info()
    }
}

/// The listener's connections under `limits`: no Nagle delay (a setpoint stream's messages
/// are small), at most `max_connections` held, each with its handshake deadline. A connection
/// over the cap is dropped as soon as it is accepted, and logged.
pub fn incoming(
    listener: TcpListener,
    limits: &ServerLimits,
) -> impl Stream<Item = io::Result<Guarded<TcpStream>>> {
    let slots = Arc::new(Semaphore::new(limits.max_connections as usize));
    let max = limits.max_connections;
    let handshake = Duration::from_millis(u64::from(limits.handshake_timeout_ms));
    tokio_stream::wrappers::TcpListenerStream::new(listener).filter_map(move |accepted| {
        let stream = match accepted {
            Ok(s) => s,
            // A failed accept (out of file descriptors, a reset before accept) ends nothing.
            Err(e) => {
                tracing::warn!(%e, "accepting a connection failed");
                return None;
            }
        };
        let Ok(permit) = Arc::clone(&slots).try_acquire_owned() else {
            tracing::warn!(
                peer = ?stream.peer_addr().ok(),
                max,
                "connection refused: daemon.limits.max_connections reached"
            );
            return None;
        };
        // Best effort: a socket that cannot take the option still works.
        let _ = stream.set_nodelay(true);
        Some(Ok(Guarded::new(stream, permit, handshake)))
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use tokio::io::AsyncReadExt;

    fn limits(per_connection: u32, total: u32) -> StreamLimits {
        StreamLimits::new(&ServerLimits {
            max_streams_per_connection: per_connection,
            max_streams_total: total,
            ..ServerLimits::default()
        })
    }

    #[test]
    fn streams_over_the_per_connection_cap_are_resource_exhausted() {
        let l = limits(2, 10);
        let a: Option<SocketAddr> = Some("127.0.0.1:1000".parse().unwrap());
        let b: Option<SocketAddr> = Some("127.0.0.1:1001".parse().unwrap());
        let p1 = l.acquire(a).unwrap();
        let _p2 = l.acquire(a).unwrap();
        let e = l.acquire(a).unwrap_err();
        assert_eq!(e.code(), tonic::Code::ResourceExhausted);
        assert!(e.message().contains("max_streams_per_connection"), "{e}");
        // Another connection has its own count.
        let _p3 = l.acquire(b).unwrap();
        // A closed stream frees its place.
        drop(p1);
        let _p4 = l.acquire(a).unwrap();
        assert_eq!(l.open(), 3);
    }

    #[test]
    fn streams_over_the_total_cap_are_resource_exhausted() {
        let l = limits(10, 3);
        let held: Vec<_> = (0..3)
            .map(|i| {
                l.acquire(Some(SocketAddr::from(([127, 0, 0, 1], 2000 + i))))
                    .unwrap()
            })
            .collect();
        let e = l
            .acquire(Some("127.0.0.1:3000".parse().unwrap()))
            .unwrap_err();
        assert_eq!(e.code(), tonic::Code::ResourceExhausted);
        assert!(e.message().contains("max_streams_total"), "{e}");
        drop(held);
        assert_eq!(l.open(), 0);
        // Nothing is left behind per connection either.
        assert!(l.counts.lock().unwrap().per_connection.is_empty());
    }

    #[test]
    fn refused_calls_from_many_connections_leave_nothing_behind() {
        // A connection refused at a cap of 0 (or at the total) must not leave a count of 0
        // behind: a map keyed by peer address would grow with every new connection.
        let l = limits(0, 10);
        for port in 0..100 {
            let e = l
                .acquire(Some(SocketAddr::from(([127, 0, 0, 1], 4000 + port))))
                .unwrap_err();
            assert!(e.message().contains("max_streams_per_connection"), "{e}");
        }
        assert!(l.counts.lock().unwrap().per_connection.is_empty());
    }

    #[test]
    fn caps_set_on_one_clone_hold_for_every_clone() {
        // The server sets the caps on the Api it was given; clones made before (a test's
        // handle) count the same streams.
        let before = StreamLimits::default();
        let server = before.clone();
        server.set_caps(&ServerLimits {
            max_streams_per_connection: 1,
            max_streams_total: 5,
            ..ServerLimits::default()
        });
        let a: Option<SocketAddr> = Some("127.0.0.1:1000".parse().unwrap());
        let _p = server.acquire(a).unwrap();
        assert_eq!(before.open(), 1);
        let e = before.acquire(a).unwrap_err();
        assert!(e.message().contains("max_streams_per_connection"), "{e}");
    }

    async fn serve_raw(limits: ServerLimits) -> (SocketAddr, tokio::task::JoinHandle<()>) {
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let task = tokio::spawn(async move {
            let conns = incoming(listener, &limits);
            tokio::pin!(conns);
            let mut held = Vec::new();
            while let Some(Ok(mut c)) = conns.next().await {
                // Read like hyper would, closing the connection on an error.
                held.push(tokio::spawn(async move {
                    let mut buf = [0u8; 64];
                    while let Ok(n) = c.read(&mut buf).await {
                        if n == 0 {
                            break;
                        }
                    }
                }));
            }
        });
        (addr, task)
    }

    /// Reads until the server closes the connection (EOF or a reset).
    async fn closed_by_server(s: &mut TcpStream) {
        let mut buf = [0u8; 8];
        loop {
            match s.read(&mut buf).await {
                Ok(0) | Err(_) => return,
                Ok(_) => {}
            }
        }
    }

    /// Streams are many small writes: without TCP_NODELAY, Nagle's algorithm holds each one
    /// back until the client's delayed ACK (up to 40 ms; this was the telemetry bench's p99).
    /// tonic sets it only on listeners it binds itself.
    #[tokio::test]
    async fn accepted_connections_do_not_wait_for_acks() {
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let conns = incoming(listener, &ServerLimits::default());
        tokio::pin!(conns);
        let _client = TcpStream::connect(addr).await.unwrap();
        let accepted = conns.next().await.unwrap().unwrap();
        assert!(accepted.inner.nodelay().unwrap());
    }

    #[tokio::test]
    async fn a_connection_that_never_handshakes_is_closed_after_the_timeout() {
        let (addr, task) = serve_raw(ServerLimits {
            handshake_timeout_ms: 200,
            ..ServerLimits::default()
        })
        .await;
        let mut silent = TcpStream::connect(addr).await.unwrap();
        // A few bytes, less than a preface, do not lift the deadline.
        tokio::io::AsyncWriteExt::write_all(&mut silent, b"PRI *")
            .await
            .unwrap();
        // Bounded so a regression fails instead of hanging; not a measure of speed.
        tokio::time::timeout(Duration::from_secs(30), closed_by_server(&mut silent))
            .await
            .expect("the server closed the idle connection");
        task.abort();
    }

    #[tokio::test]
    async fn connections_over_the_cap_are_closed_at_once() {
        let (addr, task) = serve_raw(ServerLimits {
            max_connections: 2,
            ..ServerLimits::default()
        })
        .await;
        let _a = TcpStream::connect(addr).await.unwrap();
        let _b = TcpStream::connect(addr).await.unwrap();
        let mut c = TcpStream::connect(addr).await.unwrap();
        tokio::time::timeout(Duration::from_secs(30), closed_by_server(&mut c))
            .await
            .expect("the third connection is closed");
        task.abort();
    }
}
