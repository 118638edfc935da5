//! Tests against real USB and a real Crazyradio. They are `#[ignore]`d, so a plain `cargo test`
//! reports them as ignored rather than passed; run them on a machine with a USB bus and a
//! Crazyradio plugged in (and the udev rule from `udev/99-crazyradio.rules` installed):
//!
//! ```text
//! cargo test -p radiod --test hardware -- --ignored
//! ```

use crtp::uri::{Address, Dongle};
use std::time::Duration;

use radiod::radio::usb_backend::open_reopenable;
use radiod::radio::{
    list_dongles, open_crazyradio, open_dongle, OpenConfig, RadioError, RadioThread, ScanRequest,
    Target,
};

fn context() -> rusb::Context {
    rusb::Context::new().expect("libusb initialises")
}

#[test]
#[ignore = "needs a Crazyradio: cargo test -p radiod --test hardware -- --ignored"]
fn first_dongle_opens_inits_and_scans() {
    let ctx = context();
    let dongles = list_dongles(&ctx).expect("list");
    for d in &dongles {
        println!("found {} firmware {}", d.describe(), d.version);
    }
    assert!(!dongles.is_empty(), "no Crazyradio on the bus");
    let (mut radio, info) =
        open_crazyradio(&ctx, &Dongle::Index(0), OpenConfig::default()).expect("open + init");
    println!(
        "opened {}: firmware {}, inline mode {:?}",
        info.describe(),
        radio.info().version,
        radio.info().inline_mode
    );
    assert!(radio.stats().control_transfers >= 8, "init sequence sent");
    let hits = radio
        .scan(&ScanRequest::all(Address::DEFAULT))
        .expect("scan");
    for h in &hits {
        println!("ack from {}", h.to_uri(Dongle::Index(0)));
    }
    println!("stats: {:?}", radio.stats());
}

#[tokio::test]
#[ignore = "needs a Crazyradio: cargo test -p radiod --test hardware -- --ignored"]
async fn first_dongle_through_the_radio_thread() {
    let ctx = context();
    let (handle, _) = open_dongle(&ctx, &Dongle::Index(0)).expect("open");
    let radio = RadioThread::open(handle, OpenConfig::default())
        .await
        .expect("init on the radio thread");
    let hits = radio
        .scan(ScanRequest::all(Address::DEFAULT))
        .await
        .expect("scan");
    println!("{} channel(s) answered", hits.len());
    let stats = radio.stats().await.expect("stats");
    assert!(stats.exchanges > 0);
}

/// The reopen-by-serial path on a real dongle. Needs a person: unplug the first Crazyradio
/// when the test says so, and plug it back (into any port) when it says so, within 30 s each.
#[tokio::test]
#[ignore = "needs a Crazyradio and someone to unplug and replug it: cargo test -p radiod \
            --test hardware -- --ignored --nocapture a_replugged"]
async fn a_replugged_dongle_is_found_again_by_serial() {
    let ctx = context();
    let (mut radio, info) = open_reopenable(&ctx, &Dongle::Index(0), OpenConfig::default())
        .await
        .expect("open");
    let serial = radio.info().serial.clone();
    assert!(radio.can_reopen());
    let target = Target {
        channel: crtp::uri::RadioChannel::DEFAULT,
        rate: crtp::uri::DataRate::Rate2M,
        address: Address::DEFAULT,
    };
    println!("opened {}: unplug it now", info.describe());
    let mut gone = false;
    for _ in 0..300 {
        if radio.exchange(target, &[0xFF]).await == Err(RadioError::Disconnected) {
            gone = true;
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert!(gone, "the dongle was not unplugged within 30 s");
    println!("gone: plug it back now");
    let mut back = None;
    for _ in 0..60 {
        match radio.reopen().await {
            Ok(()) => {
                back = Some(());
                break;
            }
            Err(e) => println!("not back yet: {e}"),
        }
        tokio::time::sleep(Duration::from_millis(500)).await;
    }
    assert!(back.is_some(), "the dongle did not come back within 30 s");
    assert_eq!(radio.info().serial, serial, "the same dongle");
    radio
        .exchange(target, &[0xFF])
        .await
        .expect("exchanges again");
    println!("back: {:?}", radio.stats().await.expect("stats"));
}

/// With a USB bus but no Crazyradio, enumeration works and finds none, and opening says so.
/// Needs libusb to start, which it cannot in a container without `/dev/bus/usb`; there this
/// test could only pass without checking anything, so it is ignored like the dongle tests.
#[test]
#[ignore = "needs a USB bus: cargo test -p radiod --test hardware -- --ignored"]
fn discovery_does_not_fail_without_dongles() {
    let ctx = context();
    let found = list_dongles(&ctx).expect("enumeration works");
    eprintln!("{} Crazyradio(s) on this machine", found.len());
    if found.is_empty() {
        let err = open_dongle(&ctx, &Dongle::Index(0)).expect_err("nothing to open");
        assert!(err.to_string().contains("no Crazyradio"), "{err}");
    }
}
