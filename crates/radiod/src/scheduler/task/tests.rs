//! The task over the real radio thread and a fake dongle (`radio::fake`): USB errors, an
//! unplug and the replug. Real time (the radio thread runs outside the runtime); every wait is
//! bounded.

use std::time::Duration;

use crtp::safelink::{LinkConfig, LinkState};
use crtp::uri::{Address, DataRate, Dongle, RadioChannel};
use crtp::usb::{AutoRetry, InlineMode, Power};
use tokio_util::sync::CancellationToken;

use super::*;
use crate::radio::fake::{FakeBus, FakeCrazyflie, FakeCrazyradio};
use crate::radio::usb_backend::{first_then, replug_target};
use crate::radio::{OpenConfig, RadioHandle, RadioThread, Target};
use crate::scheduler::core::{CfConfig, ReplyMatcher, RequestOptions};

const SERIAL: &str = "FAKE0001";
/// A setpoint-shaped packet (commander port, channel 0) no other traffic has.
const SETPOINT: [u8; 15] = [0x30, 0xAB, 0xAB, 0xAB, 0xAB, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0];

fn target(low: u8) -> Target {
    Target {
        channel: RadioChannel::new(80).expect("channel"),
        rate: DataRate::Rate2M,
        address: Address::new(0xE7E7E7E700 | u64::from(low)).expect("address"),
    }
}

fn open_config() -> OpenConfig {
    let mut o = OpenConfig {
        usb_reset: false,
        inline_mode: InlineMode::Off,
        ..OpenConfig::default()
    };
    o.radio.power = Power::Neg6Dbm;
    o.radio.arc = AutoRetry::new(9).expect("arc");
    o
}

struct Rig {
    bus: FakeBus,
    ours: FakeCrazyradio,
    handle: SchedulerHandle,
    join: tokio::task::JoinHandle<SchedulerExit>,
    shutdown: CancellationToken,
}

async fn rig(cfs: u8) -> Rig {
    rig_with(cfs, Duration::from_millis(5)).await
}

async fn rig_with(cfs: u8, stats_interval: Duration) -> Rig {
    let mut ours = FakeCrazyradio::pa_dev();
    for i in 1..=cfs {
        let t = target(i);
        ours = ours.with_crazyflie(FakeCrazyflie::new(t.channel, t.rate, t.address));
    }
    let bus = FakeBus::default();
    bus.dongles().push(ours.clone());
    let wanted = Dongle::Index(0);
    let first = bus.find(&wanted).expect("on the bus");
    let again = replug_target(&wanted, Some(SERIAL));
    let b = bus.clone();
    let radio: RadioHandle =
        RadioThread::open_with(first_then(first, move || b.find(&again)), open_config())
            .await
            .expect("opens");
    let config = SchedulerConfig {
        stats_interval,
        reopen_backoff_min: Duration::from_millis(10),
        reopen_backoff_max: Duration::from_millis(40),
        ..SchedulerConfig::default()
    };
    let shutdown = CancellationToken::new();
    let (handle, join) = spawn(radio, config, shutdown.clone());
    for i in 1..=cfs {
        let mut c = CfConfig::new(target(i));
        // The fake Crazyflie has no Safelink of its own.
        c.link = LinkConfig {
            safelink: false,
            ..LinkConfig::default()
        };
        handle.add_cf(CfId(u32::from(i)), c).await.expect("add");
    }
    Rig {
        bus,
        ours,
        handle,
        join,
        shutdown,
    }
}

/// Wait (at most 5 s of real time) for the published stats to satisfy `cond`.
async fn wait_stats(h: &SchedulerHandle, what: &str, cond: impl Fn(&SchedulerStats) -> bool) {
    for _ in 0..2500 {
        if cond(&h.stats().borrow()) {
            return;
        }
        tokio::time::sleep(Duration::from_millis(2)).await;
    }
    panic!("{what}: not reached; {:?}", h.stats().borrow().radio);
}

fn link(s: &SchedulerStats, cf: u32) -> Option<LinkState> {
    s.cfs.get(&CfId(cf)).and_then(|c| c.link_state)
}

fn every_link(s: &SchedulerStats, f: impl Fn(Option<LinkState>) -> bool) -> bool {
    !s.cfs.is_empty() && s.cfs.keys().all(|id| f(link(s, id.0)))
}

fn connected(l: Option<LinkState>) -> bool {
    l == Some(LinkState::Connected)
}

fn lost(l: Option<LinkState>) -> bool {
    matches!(l, Some(LinkState::Lost { .. }))
}

/// Chaos seed 221: a session learns its link state from the stats, and after the dongle came
/// back it waited up to a whole interval (100 ms) to hear its link was up. Here the interval
/// never elapses: every link state the test sees was published by the link event itself.
#[tokio::test]
async fn a_link_coming_up_or_going_down_is_published_at_once() {
    let r = rig_with(2, Duration::from_secs(3600)).await;
    wait_stats(&r.handle, "connected", |s| every_link(s, connected)).await;
    r.ours.unplug();
    r.bus.dongles().clear();
    wait_stats(&r.handle, "lost", |s| every_link(s, lost)).await;
    let back = r.ours.replugged();
    r.bus.dongles().push(back.clone());
    wait_stats(&r.handle, "back", |s| every_link(s, connected)).await;
    r.shutdown.cancel();
    assert_eq!(r.join.await.expect("join"), SchedulerExit::Shutdown);
}

#[tokio::test]
async fn an_unplug_loses_every_link_at_once_and_the_replugged_dongle_is_reopened() {
    let r = rig(2).await;
    r.handle.set_setpoint(CfId(1), &SETPOINT).expect("setpoint");
    wait_stats(&r.handle, "connected", |s| {
        every_link(s, connected) && s.cfs[&CfId(1)].setpoints_sent > 0
    })
    .await;

    r.ours.unplug();
    r.bus.dongles().clear();
    wait_stats(&r.handle, "lost", |s| {
        s.radio.unplugged && every_link(s, lost)
    })
    .await;
    // Requests fail at once; setpoints set meanwhile are not kept for later.
    let m = ReplyMatcher::echo_prefix(&[0xA2, 1], 1).expect("matcher");
    assert_eq!(
        r.handle
            .request(CfId(2), &[0xA2, 1], m, RequestOptions::default())
            .await,
        Err(RequestError::LinkLost)
    );
    r.handle.set_setpoint(CfId(1), &SETPOINT).expect("setpoint");
    wait_stats(&r.handle, "looked for again", |s| {
        s.radio.reopen_attempts >= 3
    })
    .await;
    let s = r.handle.stats_now().await.expect("still running");
    assert!(s.radio.unplugged);
    assert_eq!((s.radio.unplugs, s.radio.replugs), (1, 0));

    let back = r.ours.replugged();
    // The same vehicles on the air: count only what reaches them from now on.
    for cf in back.state().crazyflies.iter_mut() {
        cf.received.clear();
    }
    r.bus.dongles().push(back.clone());
    wait_stats(&r.handle, "back", |s| {
        !s.radio.unplugged && s.radio.replugs == 1 && every_link(s, connected)
    })
    .await;
    {
        let st = back.state();
        assert!(st.claimed, "reopened");
        let o = open_config();
        assert_eq!(
            (st.settings.power, st.settings.arc),
            (o.radio.power, o.radio.arc)
        );
        // Nothing from before the unplug reached a vehicle after it: no setpoint at all.
        for cf in &st.crazyflies {
            assert!(
                !cf.received.iter().any(|p| p.first() == Some(&SETPOINT[0])),
                "a setpoint went out after the replug: {:?}",
                cf.received
            );
        }
    }
    r.shutdown.cancel();
    assert_eq!(r.join.await.expect("join"), SchedulerExit::Shutdown);
}

#[tokio::test]
async fn transient_usb_errors_are_retried_and_a_run_of_them_is_handled_as_an_unplug() {
    let r = rig(1).await;
    wait_stats(&r.handle, "connected", |s| every_link(s, connected)).await;

    r.ours.fail_next_bulk_out(3, rusb::Error::Timeout);
    wait_stats(&r.handle, "retried", |s| {
        s.radio.usb_transient_errors >= 3 && s.radio.usb_retries >= 3
    })
    .await;
    let s = r.handle.stats_now().await.expect("running");
    assert_eq!(s.radio.unplugs, 0, "{:?}", s.radio);
    assert!(connected(link(&s, 1)));

    // One more than the limit in a row: persistent. The dongle is still there, so the first
    // reopen finds it.
    let before = s.radio.usb_transient_errors;
    r.ours
        .fail_next_bulk_out(TRANSIENT_ERROR_LIMIT as usize + 1, rusb::Error::Pipe);
    wait_stats(&r.handle, "unplugged and back", |s| {
        s.radio.unplugs == 1 && s.radio.replugs == 1 && every_link(s, connected)
    })
    .await;
    let s = r.handle.stats_now().await.expect("running");
    assert_eq!(
        s.radio.usb_transient_errors - before,
        u64::from(TRANSIENT_ERROR_LIMIT) + 1
    );
    r.shutdown.cancel();
    assert_eq!(r.join.await.expect("join"), SchedulerExit::Shutdown);
}
