//! One OS thread per dongle, and the async handle that feeds it.
//!
//! libusb's synchronous calls block for up to their timeout, which must never happen on a tokio
//! worker. So each [`Crazyradio`] lives on a thread of its own that does nothing but take a
//! command, run it to completion and send the result back on the command's oneshot. Commands
//! are executed strictly in order: the radio is half-duplex, and the scheduler that owns the
//! [`RadioHandle`] has already decided the order.
//!
//! # Backpressure
//! The command queue holds [`COMMAND_QUEUE_CAPACITY`] commands. When it is full the caller's
//! `await` waits for a slot: commands are never dropped and never fail for being too many. A
//! scheduler that awaits each exchange (the normal case) has at most one command in flight, so
//! the bound only matters for callers that pipeline. The queue is FIFO, so anything urgent (an
//! emergency stop) waits behind whatever is already queued: the scheduler keeps at most one
//! command in flight so that this is at most one exchange.
//!
//! # Exit
//! The thread exits when the handle is dropped (the queue closes; whatever is running finishes
//! first), or right after a command reports [`RadioError::Disconnected`]. In both cases it drops
//! the USB handle and then publishes a [`ThreadExit`]. Commands still queued at that point are
//! dropped unrun, and their callers get `Disconnected`, as does every later call.
//!
//! # Reopen
//! A handle from [`RadioThread::open_with`] keeps the function that found its dongle (the
//! daemon's finds it by serial number) and the open settings. [`RadioHandle::reopen`] closes
//! the old thread's queue, waits for it to let go of the USB handle (at most the command it is
//! running, one USB timeout), and opens the dongle again on a new thread with the power, ARC
//! and ARD of the last `configure`. A handle from [`RadioThread::open`] or
//! [`RadioThread::spawn`] has no way to find its dongle again: its `reopen` fails with
//! `Disconnected`.

use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::thread;

use tokio::sync::{mpsc, oneshot, watch};

use crtp::safelink::Frame;

use super::{
    to_frame, AckReply, BroadcastTarget, Crazyradio, OpenConfig, Radio, RadioConfig, RadioError,
    RadioInfo, RadioStats, ScanHit, ScanRequest, Target, UsbDevice,
};

/// Commands a radio thread queues. Small, because a caller that has more than this many
/// commands outstanding is queueing air time it cannot take back; big enough that a pipelining
/// caller (a pair of broadcasts plus an exchange) does not stall on the queue itself.
pub const COMMAND_QUEUE_CAPACITY: usize = 8;

type Reply<T> = oneshot::Sender<Result<T, RadioError>>;

enum Command {
    Exchange {
        target: Target,
        packet: Frame,
        reply: Reply<AckReply>,
    },
    Broadcast {
        target: BroadcastTarget,
        packet: Frame,
        reply: Reply<()>,
    },
    BroadcastPair {
        target: BroadcastTarget,
        a: Frame,
        b: Frame,
        reply: Reply<()>,
    },
    Configure {
        config: RadioConfig,
        reply: Reply<()>,
    },
    Scan {
        request: ScanRequest,
        reply: Reply<Vec<ScanHit>>,
    },
    Stats {
        reply: Reply<RadioStats>,
    },
}

/// Why a radio thread stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ThreadExit {
    /// Its handle was dropped.
    HandleDropped,
    /// The dongle went away.
    Disconnected,
    /// Opening the dongle failed (the error went to the caller of [`RadioThread::open`]).
    OpenFailed,
    /// The thread ended without saying why: it panicked.
    Panicked,
}

/// Starts radio threads.
#[derive(Debug)]
pub struct RadioThread;

/// What a reopen returns: a new handle on a new thread.
type Opening = Pin<Box<dyn Future<Output = Result<RadioHandle, RadioError>> + Send>>;

/// How a handle opens its dongle again (see the module docs).
struct Reopener(Box<dyn Fn(OpenConfig) -> Opening + Send + Sync>);

impl core::fmt::Debug for Reopener {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str("Reopener")
    }
}

impl RadioThread {
    /// Move an already open dongle onto its own thread.
    pub fn spawn<D: UsbDevice + Send + 'static>(
        radio: Crazyradio<D>,
    ) -> Result<RadioHandle, RadioError> {
        let info = radio.info().clone();
        let (commands, rx) = mpsc::channel(COMMAND_QUEUE_CAPACITY);
        let (exit_tx, exit) = watch::channel(None);
        spawn_named(&info, move || serve(radio, rx, exit_tx))?;
        Ok(RadioHandle {
            commands,
            info,
            exit,
            open: OpenConfig::default(),
            reopener: None,
        })
    }

    /// Open `device` on a new thread (the open sequence blocks for several transfers too) and
    /// return its handle once the dongle is ready.
    pub async fn open<D: UsbDevice + Send + 'static>(
        device: D,
        config: OpenConfig,
    ) -> Result<RadioHandle, RadioError> {
        Self::start(move || Ok(device), config).await
    }

    /// Open the dongle `find` returns, like [`RadioThread::open`], and keep `find` for
    /// [`RadioHandle::reopen`]. `find` runs on the radio's thread (listing the bus blocks) and
    /// must return the same dongle every time (the daemon's looks it up by serial number);
    /// while the dongle is not there it fails, with `Disconnected` or `NotFound`.
    pub async fn open_with<D, F>(find: F, config: OpenConfig) -> Result<RadioHandle, RadioError>
    where
        D: UsbDevice + Send + 'static,
        F: Fn() -> Result<D, RadioError> + Send + Sync + 'static,
    {
        let find = Arc::new(find);
        let first = Arc::clone(&find);
        let mut handle = Self::start(move || first(), config).await?;
        handle.reopener = Some(Reopener(Box::new(move |config| {
            let find = Arc::clone(&find);
            Box::pin(Self::start(move || find(), config))
        })));
        Ok(handle)
    }

    async fn start<D, F>(find: F, config: OpenConfig) -> Result<RadioHandle, RadioError>
    where
        D: UsbDevice + Send + 'static,
        F: FnOnce() -> Result<D, RadioError> + Send + 'static,
    {
        let (commands, rx) = mpsc::channel(COMMAND_QUEUE_CAPACITY);
        let (exit_tx, exit) = watch::channel(None);
        let (ready_tx, ready) = oneshot::channel();
        let name = "radio".to_owned();
        thread::Builder::new()
            .name(name)
            .spawn(
                move || match find().and_then(|d| Crazyradio::open(d, config)) {
                    Ok(radio) => {
                        if ready_tx.send(Ok(radio.info().clone())).is_ok() {
                            serve(radio, rx, exit_tx);
                        } else {
                            // Nobody is waiting for this radio any more.
                            drop(radio);
                            exit_tx.send_replace(Some(ThreadExit::HandleDropped));
                        }
                    }
                    Err(e) => {
                        let _ = ready_tx.send(Err(e));
                        exit_tx.send_replace(Some(ThreadExit::OpenFailed));
                    }
                },
            )
            .map_err(|e| RadioError::ThreadSpawn(e.to_string()))?;
        let info = ready.await.map_err(|_| RadioError::Disconnected)??;
        Ok(RadioHandle {
            commands,
            info,
            exit,
            open: config,
            reopener: None,
        })
    }
}

fn spawn_named(info: &RadioInfo, f: impl FnOnce() + Send + 'static) -> Result<(), RadioError> {
    let name = match &info.serial {
        Some(s) => format!("radio-{s}"),
        None => "radio".to_owned(),
    };
    thread::Builder::new()
        .name(name)
        .spawn(f)
        .map(drop)
        .map_err(|e| RadioError::ThreadSpawn(e.to_string()))
}

/// The thread's loop. `blocking_recv` is tokio's way to receive outside a runtime: this thread
/// has none, and needs none.
fn serve<D: UsbDevice>(
    mut radio: Crazyradio<D>,
    mut commands: mpsc::Receiver<Command>,
    exit: watch::Sender<Option<ThreadExit>>,
) {
    fn answer<T>(reply: Reply<T>, result: Result<T, RadioError>) -> bool {
        let fatal = result.as_ref().is_err_and(RadioError::is_fatal);
        // A caller that stopped waiting does not change what happened on the air.
        let _ = reply.send(result);
        fatal
    }
    let reason = loop {
        let Some(cmd) = commands.blocking_recv() else {
            break ThreadExit::HandleDropped;
        };
        let fatal = match cmd {
            Command::Exchange {
                target,
                packet,
                reply,
            } => answer(reply, radio.exchange(target, &packet)),
            Command::Broadcast {
                target,
                packet,
                reply,
            } => answer(reply, radio.broadcast(target, &packet)),
            Command::BroadcastPair {
                target,
                a,
                b,
                reply,
            } => answer(reply, radio.broadcast_pair(target, &a, &b)),
            Command::Configure { config, reply } => answer(reply, radio.configure(config)),
            Command::Scan { request, reply } => answer(reply, radio.scan(&request)),
            Command::Stats { reply } => answer(reply, Ok(radio.stats())),
        };
        if fatal {
            break ThreadExit::Disconnected;
        }
    };
    // Queued commands are dropped with the receiver; their callers see `Disconnected`.
    drop(commands);
    // Release the USB handle before telling anyone we are gone, so a reopen can claim it.
    drop(radio);
    exit.send_replace(Some(reason));
}

/// The async side of a radio thread. Not `Clone`: one scheduler owns a radio. Dropping it stops
/// the thread.
#[derive(Debug)]
pub struct RadioHandle {
    commands: mpsc::Sender<Command>,
    info: RadioInfo,
    exit: watch::Receiver<Option<ThreadExit>>,
    /// The open settings, `radio` kept equal to the last `configure`: what a reopen uses.
    open: OpenConfig,
    reopener: Option<Reopener>,
}

impl RadioHandle {
    async fn call<T>(&self, make: impl FnOnce(Reply<T>) -> Command) -> Result<T, RadioError> {
        let (tx, rx) = oneshot::channel();
        // Waits while the queue is full (the documented policy); fails only once the thread
        // has gone.
        self.commands
            .send(make(tx))
            .await
            .map_err(|_| RadioError::Disconnected)?;
        rx.await.map_err(|_| RadioError::Disconnected)?
    }

    pub async fn exchange(&self, target: Target, packet: &[u8]) -> Result<AckReply, RadioError> {
        let packet = to_frame(packet, "radio packet")?;
        self.call(|reply| Command::Exchange {
            target,
            packet,
            reply,
        })
        .await
    }

    pub async fn broadcast(
        &self,
        target: BroadcastTarget,
        packet: &[u8],
    ) -> Result<(), RadioError> {
        let packet = to_frame(packet, "broadcast packet")?;
        self.call(|reply| Command::Broadcast {
            target,
            packet,
            reply,
        })
        .await
    }

    pub async fn broadcast_pair(
        &self,
        target: BroadcastTarget,
        a: &[u8],
        b: &[u8],
    ) -> Result<(), RadioError> {
        let a = to_frame(a, "broadcast packet")?;
        let b = to_frame(b, "broadcast packet")?;
        self.call(|reply| Command::BroadcastPair {
            target,
            a,
            b,
            reply,
        })
        .await
    }

    /// Kept for a reopen even if this call fails: the settings are what the caller wants.
    pub async fn configure(&mut self, config: RadioConfig) -> Result<(), RadioError> {
        self.open.radio = config;
        self.call(|reply| Command::Configure { config, reply })
            .await
    }

    pub async fn scan(&self, request: ScanRequest) -> Result<Vec<ScanHit>, RadioError> {
        self.call(|reply| Command::Scan { request, reply }).await
    }

    pub async fn stats(&self) -> Result<RadioStats, RadioError> {
        self.call(|reply| Command::Stats { reply }).await
    }

    pub fn info(&self) -> &RadioInfo {
        &self.info
    }

    /// Free command slots right now (0 means the next call waits).
    pub fn queue_free(&self) -> usize {
        self.commands.capacity()
    }

    /// Whether [`RadioHandle::reopen`] can find the dongle again (see the module docs).
    pub fn can_reopen(&self) -> bool {
        self.reopener.is_some()
    }

    /// Let go of the dongle and open it again on a new thread (see the module docs). On
    /// failure the handle stays closed: every call fails with `Disconnected` until a reopen
    /// succeeds.
    pub async fn reopen(&mut self) -> Result<(), RadioError> {
        let exited = self.exited();
        // A sender whose receiver is gone: the old thread's queue closes, and calls made
        // before the new thread is up fail at once.
        let (closed, _) = mpsc::channel(1);
        drop(core::mem::replace(&mut self.commands, closed));
        exited.await;
        let Some(reopener) = &self.reopener else {
            return Err(RadioError::Disconnected);
        };
        let fresh = (reopener.0)(self.open).await?;
        self.commands = fresh.commands;
        self.info = fresh.info;
        self.exit = fresh.exit;
        Ok(())
    }

    /// Why the thread stopped, if it has.
    pub fn exit_status(&self) -> Option<ThreadExit> {
        *self.exit.borrow()
    }

    /// Resolves when the thread has stopped and released the dongle. The future does not
    /// borrow the handle: take it before dropping the handle to wait for the thread to finish.
    pub fn exited(&self) -> impl core::future::Future<Output = ThreadExit> + Send + 'static {
        let mut exit = self.exit.clone();
        async move {
            match exit.wait_for(Option::is_some).await {
                Ok(e) => e.unwrap_or(ThreadExit::Panicked),
                // The sender went without a word: the thread unwound.
                Err(_) => ThreadExit::Panicked,
            }
        }
    }
}

/// Forwards to the inherent methods, which take `&self` (but `configure` and `reopen`): a
/// shared handle can queue calls from several tasks, which the trait's `&mut self` cannot.
impl Radio for RadioHandle {
    fn exchange(
        &mut self,
        target: Target,
        packet: &[u8],
    ) -> impl core::future::Future<Output = Result<AckReply, RadioError>> + Send {
        RadioHandle::exchange(self, target, packet)
    }

    fn broadcast(
        &mut self,
        target: BroadcastTarget,
        packet: &[u8],
    ) -> impl core::future::Future<Output = Result<(), RadioError>> + Send {
        RadioHandle::broadcast(self, target, packet)
    }

    fn broadcast_pair(
        &mut self,
        target: BroadcastTarget,
        a: &[u8],
        b: &[u8],
    ) -> impl core::future::Future<Output = Result<(), RadioError>> + Send {
        RadioHandle::broadcast_pair(self, target, a, b)
    }

    fn configure(
        &mut self,
        config: RadioConfig,
    ) -> impl core::future::Future<Output = Result<(), RadioError>> + Send {
        RadioHandle::configure(self, config)
    }

    fn scan(
        &mut self,
        request: ScanRequest,
    ) -> impl core::future::Future<Output = Result<Vec<ScanHit>, RadioError>> + Send {
        RadioHandle::scan(self, request)
    }

    fn stats(
        &mut self,
    ) -> impl core::future::Future<Output = Result<RadioStats, RadioError>> + Send {
        RadioHandle::stats(self)
    }

    fn info(&self) -> &RadioInfo {
        RadioHandle::info(self)
    }

    fn reopen(&mut self) -> impl core::future::Future<Output = Result<(), RadioError>> + Send {
        RadioHandle::reopen(self)
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;
    use std::time::Duration;

    use super::*;
    use crate::radio::fake::{FakeBus, FakeCrazyflie, FakeCrazyradio};
    use crate::radio::usb_backend::{first_then, replug_target};
    use crtp::uri::{Address, DataRate, Dongle, RadioChannel};
    use crtp::usb::{Ard, AutoRetry, InlineMode, Power};

    const A: u64 = 0xE7E7E7E701;

    fn target() -> Target {
        Target {
            channel: RadioChannel::new(80).expect("channel"),
            rate: DataRate::Rate2M,
            address: Address::new(A).expect("40 bits"),
        }
    }
    fn fake() -> FakeCrazyradio {
        let t = target();
        FakeCrazyradio::pa_dev().with_crazyflie(FakeCrazyflie::new(t.channel, t.rate, t.address))
    }
    fn config() -> OpenConfig {
        OpenConfig {
            usb_reset: true,
            inline_mode: InlineMode::OnWithRssi,
            ..OpenConfig::default()
        }
    }
    /// Poll `cond` for up to 2 s of real time: the radio thread runs outside the runtime.
    async fn wait_until(mut cond: impl FnMut() -> bool) {
        for _ in 0..1000 {
            if cond() {
                return;
            }
            tokio::time::sleep(Duration::from_millis(2)).await;
        }
        panic!("condition not reached in time");
    }
    async fn within<F: core::future::Future>(f: F) -> F::Output {
        tokio::time::timeout(Duration::from_secs(5), f)
            .await
            .expect("finished in time")
    }

    /// What a scheduler will look like: generic over the backend.
    async fn poll_once<R: Radio>(radio: &mut R) -> Result<AckReply, RadioError> {
        radio.exchange(target(), &[0xFF]).await
    }

    #[tokio::test]
    async fn exchanges_through_the_handle() {
        let fake = fake();
        let mut handle = RadioThread::open(fake.clone(), config())
            .await
            .expect("opens");
        assert_eq!(handle.info().serial.as_deref(), Some("FAKE0001"));
        let reply = poll_once(&mut handle).await.expect("exchange");
        assert!(reply.acked());
        let bc = BroadcastTarget {
            channel: target().channel,
            rate: DataRate::Rate2M,
        };
        Radio::broadcast(&mut handle, bc, &[0x60, 1])
            .await
            .expect("broadcast");
        Radio::broadcast_pair(&mut handle, bc, &[1; 20], &[2; 20])
            .await
            .expect("pair");
        let hits = Radio::scan(&mut handle, ScanRequest::all(target().address))
            .await
            .expect("scan");
        assert_eq!(hits.len(), 1);
        Radio::configure(&mut handle, RadioConfig::default())
            .await
            .expect("configure");
        let stats = Radio::stats(&mut handle).await.expect("stats");
        assert_eq!(stats.broadcast_packets, 3);
        assert_eq!(stats.exchanges, 1 + 3 * 126);
        // Bad input fails on the caller's side, before reaching the queue.
        assert!(matches!(
            handle.exchange(target(), &[]).await,
            Err(RadioError::Framing(_))
        ));
        assert_eq!(handle.exit_status(), None);
    }

    #[tokio::test]
    async fn spawn_takes_an_open_radio() {
        let fake = fake();
        let radio = Crazyradio::open(fake.clone(), config()).expect("opens");
        let handle = RadioThread::spawn(radio).expect("spawns");
        assert!(handle
            .exchange(target(), &[0xFF])
            .await
            .expect("ok")
            .acked());
    }

    #[tokio::test]
    async fn open_errors_reach_the_caller() {
        let fake = FakeCrazyradio::new(0x0029);
        let err = RadioThread::open(fake.clone(), config())
            .await
            .expect_err("too old");
        assert!(matches!(err, RadioError::UnsupportedFirmware(_)));
        wait_until(|| fake.other_handles() == 0).await;
    }

    #[tokio::test]
    async fn unplug_mid_exchange_reports_disconnected_and_the_thread_exits() {
        let fake = fake();
        let handle = RadioThread::open(fake.clone(), config())
            .await
            .expect("opens");
        let exited = handle.exited();
        fake.unplug_during_next_exchange();
        assert_eq!(
            handle.exchange(target(), &[0xFF]).await,
            Err(RadioError::Disconnected)
        );
        assert_eq!(within(exited).await, ThreadExit::Disconnected);
        assert_eq!(handle.exit_status(), Some(ThreadExit::Disconnected));
        // The thread has let go of the device.
        assert_eq!(fake.other_handles(), 0);
        assert_eq!(
            handle.exchange(target(), &[0xFF]).await,
            Err(RadioError::Disconnected)
        );
        assert_eq!(handle.stats().await, Err(RadioError::Disconnected));
    }

    #[tokio::test]
    async fn an_unplugged_dongle_is_found_again_by_serial_and_configured_as_before() {
        let other = FakeCrazyradio::pa();
        other.state().serial = Some("OTHER002".to_owned());
        let ours = fake();
        let bus = FakeBus::default();
        bus.dongles().extend([other.clone(), ours.clone()]);
        let wanted = Dongle::Index(1);
        let first = bus.find(&wanted).expect("on the bus");
        let again = replug_target(&wanted, Some("FAKE0001"));
        let b = bus.clone();
        let mut handle =
            RadioThread::open_with(first_then(first, move || b.find(&again)), config())
                .await
                .expect("opens");
        assert!(handle.can_reopen());
        let radio = RadioConfig {
            power: Power::Neg12Dbm,
            arc: AutoRetry::new(7).expect("arc"),
            ard: Ard::DEFAULT,
        };
        handle.configure(radio).await.expect("configure");

        let exited = handle.exited();
        ours.unplug_during_next_exchange();
        assert_eq!(
            handle.exchange(target(), &[0xFF]).await,
            Err(RadioError::Disconnected)
        );
        assert_eq!(within(exited).await, ThreadExit::Disconnected);
        bus.dongles()
            .retain(|d| d.state().serial.as_deref() != Some("FAKE0001"));
        // Gone: the other dongle, now the only one, is never taken for it.
        assert!(matches!(
            handle.reopen().await,
            Err(RadioError::NotFound { found: 1, .. })
        ));
        assert_eq!(
            handle.exchange(target(), &[0xFF]).await,
            Err(RadioError::Disconnected)
        );
        // Plugged back into the first port: a new index, the same serial.
        let back = ours.replugged();
        bus.dongles().insert(0, back.clone());
        handle.reopen().await.expect("back");
        assert_eq!(handle.info().serial.as_deref(), Some("FAKE0001"));
        assert!(handle
            .exchange(target(), &[0xFF])
            .await
            .expect("exchange")
            .acked());
        {
            let st = back.state();
            assert!(st.claimed);
            assert_eq!(
                (st.settings.power, st.settings.arc),
                (radio.power, radio.arc)
            );
        }
        assert!(!other.state().claimed, "the other dongle was left alone");
        assert_eq!(
            handle.stats().await.expect("stats").exchanges,
            1,
            "counted afresh"
        );
    }

    #[tokio::test]
    async fn a_handle_opened_from_one_device_cannot_reopen() {
        let fake = fake();
        let mut handle = RadioThread::open(fake.clone(), config())
            .await
            .expect("opens");
        assert!(!handle.can_reopen());
        assert_eq!(handle.reopen().await, Err(RadioError::Disconnected));
        // The old thread let go of the dongle, and the handle is closed.
        wait_until(|| fake.other_handles() == 0).await;
        assert_eq!(
            handle.exchange(target(), &[0xFF]).await,
            Err(RadioError::Disconnected)
        );
    }

    #[tokio::test]
    async fn dropping_the_handle_stops_the_thread() {
        let fake = fake();
        let handle = RadioThread::open(fake.clone(), config())
            .await
            .expect("opens");
        let exited = handle.exited();
        drop(handle);
        assert_eq!(within(exited).await, ThreadExit::HandleDropped);
        assert_eq!(fake.other_handles(), 0);
    }

    #[tokio::test]
    async fn the_queue_is_bounded_and_a_full_queue_makes_callers_wait() {
        let fake = fake();
        let handle = Arc::new(
            RadioThread::open(fake.clone(), config())
                .await
                .expect("opens"),
        );
        assert_eq!(handle.queue_free(), COMMAND_QUEUE_CAPACITY);
        fake.hold_bulk_out(true);
        let n = COMMAND_QUEUE_CAPACITY + 2;
        let tasks: Vec<_> = (0..n)
            .map(|i| {
                let h = Arc::clone(&handle);
                tokio::spawn(async move { h.exchange(target(), &[0x30, i as u8]).await })
            })
            .collect();
        // One command stuck in the dongle, CAPACITY queued behind it, one caller waiting.
        wait_until(|| fake.state().held_writes == 1 && handle.queue_free() == 0).await;
        tokio::time::sleep(Duration::from_millis(20)).await;
        assert!(
            tasks.iter().all(|t| !t.is_finished()),
            "nobody failed or got dropped"
        );
        assert_eq!(fake.state().bulk_out.len(), 0);
        fake.hold_bulk_out(false);
        for t in tasks {
            assert!(within(t).await.expect("task").expect("exchange").acked());
        }
        // Every command went out, in the order it was issued.
        let sent: Vec<u8> = fake.state().bulk_out.iter().map(|b| b[1]).collect();
        assert_eq!(sent, (0..n as u8).collect::<Vec<_>>());
        assert_eq!(handle.queue_free(), COMMAND_QUEUE_CAPACITY);
    }

    #[tokio::test]
    async fn queued_commands_fail_with_disconnected_when_the_dongle_goes() {
        let fake = fake();
        let handle = Arc::new(
            RadioThread::open(fake.clone(), config())
                .await
                .expect("opens"),
        );
        fake.hold_bulk_out(true);
        let tasks: Vec<_> = (0..4)
            .map(|_| {
                let h = Arc::clone(&handle);
                tokio::spawn(async move { h.exchange(target(), &[0xFF]).await })
            })
            .collect();
        wait_until(|| fake.state().held_writes == 1).await;
        fake.unplug();
        for t in tasks {
            assert_eq!(
                within(t).await.expect("task"),
                Err(RadioError::Disconnected)
            );
        }
        assert_eq!(within(handle.exited()).await, ThreadExit::Disconnected);
    }
}
