//! Bounded server streams that drop the oldest message when a client reads too slowly.
//!
//! Every streaming RPC hands its client a [`DropOldestStream`]; the producer side, a
//! [`DropOldest`], never waits: when the buffer is full the oldest buffered message goes and
//! the stream's drop counter grows. The consumer stamps each message with that counter (the
//! proto's `dropped` field) as it hands it to tonic, so a client can tell a quiet stream from a
//! lossy one. A slow client therefore costs one buffer of memory and nothing else: never a
//! radio's time, never another client's messages.

use std::collections::VecDeque;
use std::pin::Pin;
use std::sync::{Arc, Mutex, PoisonError};
use std::task::{Context, Poll, Waker};

use tonic::Status;

/// Messages buffered per stream unless a service says otherwise.
pub const DEFAULT_CAPACITY: usize = 256;

#[derive(Debug)]
struct State<T> {
    buf: VecDeque<Result<T, Status>>,
    capacity: usize,
    dropped: u64,
    closed: bool,
    /// The consumer is gone: producers should stop.
    cancelled: bool,
    /// Live [`DropOldest`] clones; the stream ends when the last one goes.
    producers: usize,
    waker: Option<Waker>,
}

type Shared<T> = Arc<Mutex<State<T>>>;

fn lock<T>(s: &Shared<T>) -> std::sync::MutexGuard<'_, State<T>> {
    s.lock().unwrap_or_else(PoisonError::into_inner)
}

/// The producer side. Cheap to clone; the stream ends when every clone is dropped or
/// [`DropOldest::close`] is called.
#[derive(Debug)]
pub struct DropOldest<T> {
    shared: Shared<T>,
}

impl<T> Clone for DropOldest<T> {
    fn clone(&self) -> Self {
        lock(&self.shared).producers += 1;
        DropOldest {
            shared: Arc::clone(&self.shared),
        }
    }
}

impl<T> Drop for DropOldest<T> {
    fn drop(&mut self) {
        let mut s = lock(&self.shared);
        s.producers = s.producers.saturating_sub(1);
        if s.producers == 0 {
            s.closed = true;
            if let Some(w) = s.waker.take() {
                w.wake();
            }
        }
    }
}

/// A stamp function: put the drop count into a message (its `dropped` field).
pub type Stamp<T> = fn(&mut T, u64);

/// The consumer side, handed to tonic as the response stream.
#[derive(Debug)]
pub struct DropOldestStream<T> {
    shared: Shared<T>,
    stamp: Stamp<T>,
    /// The stream's place under the server's stream caps, freed with the stream.
    permit: Option<super::limits::StreamPermit>,
}

impl<T> DropOldestStream<T> {
    /// This stream holds `permit` until tonic drops it (the client cancelled or went away).
    pub fn holding(mut self, permit: super::limits::StreamPermit) -> Self {
        self.permit = Some(permit);
        self
    }
}

impl<T> Drop for DropOldestStream<T> {
    fn drop(&mut self) {
        lock(&self.shared).cancelled = true;
    }
}

/// A new bounded stream of `capacity` (at least 1) messages; `stamp` writes the drop count
/// into each message as it leaves.
pub fn channel<T>(capacity: usize, stamp: Stamp<T>) -> (DropOldest<T>, DropOldestStream<T>) {
    let shared = Arc::new(Mutex::new(State {
        buf: VecDeque::with_capacity(capacity.clamp(1, 4096)),
        capacity: capacity.max(1),
        dropped: 0,
        closed: false,
        cancelled: false,
        producers: 1,
        waker: None,
    }));
    (
        DropOldest {
            shared: Arc::clone(&shared),
        },
        DropOldestStream {
            shared,
            stamp,
            permit: None,
        },
    )
}

impl<T> DropOldest<T> {
    /// Queue `msg`; if the buffer is full the oldest message is discarded and counted. Returns
    /// `false` once the client has gone (the producer should stop).
    pub fn send(&self, msg: T) -> bool {
        self.push(Ok(msg))
    }

    /// End the stream with `status` after what is already buffered.
    pub fn fail(&self, status: Status) {
        self.push(Err(status));
        self.close();
    }

    fn push(&self, item: Result<T, Status>) -> bool {
        let mut s = lock(&self.shared);
        if s.cancelled {
            return false;
        }
        if s.closed {
            return true;
        }
        if s.buf.len() >= s.capacity {
            s.buf.pop_front();
            s.dropped += 1;
        }
        s.buf.push_back(item);
        if let Some(w) = s.waker.take() {
            w.wake();
        }
        true
    }

    /// Add `n` to the drop count without sending (a source upstream lost messages).
    pub fn count_dropped(&self, n: u64) {
        lock(&self.shared).dropped += n;
    }

    /// No more messages: the stream ends (OK) after what is buffered.
    pub fn close(&self) {
        let mut s = lock(&self.shared);
        s.closed = true;
        if let Some(w) = s.waker.take() {
            w.wake();
        }
    }

    /// The client has dropped the stream.
    pub fn is_cancelled(&self) -> bool {
        lock(&self.shared).cancelled
    }

    /// Wait until the client drops the stream (polls; for producer tasks that would otherwise
    /// wait forever on a quiet source).
    pub async fn cancelled(&self) {
        loop {
            if self.is_cancelled() {
                return;
            }
            tokio::time::sleep(std::time::Duration::from_millis(100)).await;
        }
    }

    /// Messages discarded so far.
    pub fn dropped(&self) -> u64 {
        lock(&self.shared).dropped
    }
}

impl<T: Unpin> tokio_stream::Stream for DropOldestStream<T> {
    type Item = Result<T, Status>;

    fn poll_next(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Self::Item>> {
        let this = self.get_mut();
        let mut s = lock(&this.shared);
        match s.buf.pop_front() {
            Some(Ok(mut m)) => {
                (this.stamp)(&mut m, s.dropped);
                Poll::Ready(Some(Ok(m)))
            }
            Some(Err(e)) => Poll::Ready(Some(Err(e))),
            None if s.closed => Poll::Ready(None),
            None => {
                s.waker = Some(cx.waker().clone());
                Poll::Pending
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tokio_stream::StreamExt;

    #[derive(Debug, PartialEq)]
    struct M {
        n: u32,
        dropped: u64,
    }

    fn stamp(m: &mut M, d: u64) {
        m.dropped = d;
    }

    #[tokio::test]
    async fn a_slow_reader_loses_the_oldest_and_is_told() {
        let (tx, mut rx) = channel(3, stamp);
        for n in 0..10 {
            assert!(tx.send(M { n, dropped: 0 }));
        }
        drop(tx);
        let got: Vec<M> = (&mut rx).map(Result::unwrap).collect().await;
        assert_eq!(
            got,
            vec![
                M { n: 7, dropped: 7 },
                M { n: 8, dropped: 7 },
                M { n: 9, dropped: 7 }
            ]
        );
    }

    #[tokio::test]
    async fn the_producer_learns_the_client_left() {
        let (tx, rx) = channel(2, stamp);
        assert!(tx.send(M { n: 0, dropped: 0 }));
        drop(rx);
        assert!(!tx.send(M { n: 1, dropped: 0 }));
        assert!(tx.is_cancelled());
    }

    #[tokio::test]
    async fn fail_ends_with_the_status_after_buffered_messages() {
        let (tx, mut rx) = channel(4, stamp);
        tx.send(M { n: 1, dropped: 0 });
        tx.fail(Status::unavailable("shutting down"));
        assert_eq!(rx.next().await.unwrap().unwrap().n, 1);
        assert_eq!(
            rx.next().await.unwrap().unwrap_err().code(),
            tonic::Code::Unavailable
        );
        assert!(rx.next().await.is_none());
    }
}
