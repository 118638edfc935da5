//! Garbage on the NatNet sockets: arbitrary datagrams into the codec at every bitstream version
//! and into the client state machine. Nothing may panic, the client's queues stay bounded, and
//! whatever decodes must encode again without a panic.
//!
//! Input: the first byte picks the version (3.0, 3.1, 4.0, 4.1); the rest is a list of
//! `[len_hi, len_lo, bytes...]` datagrams, each fed to `decode` and to a started client, with
//! 10 ms of its clock between them.
#![no_main]

use std::time::Duration;

use libfuzzer_sys::fuzz_target;
use mocap::natnet::{decode, encode, ClientConfig, Limits, NatNetClient, Version};

const VERSIONS: [Version; 4] = [Version::V3_0, Version::V3_1, Version::V4_0, Version::V4_1];

fuzz_target!(|data: &[u8]| {
    let Some((first, mut rest)) = data.split_first() else {
        return;
    };
    let version = VERSIONS[usize::from(*first) % VERSIONS.len()];
    let limits = Limits::default();
    let mut client = NatNetClient::new(ClientConfig {
        bitstream_override: (*first & 0x80 != 0).then_some(version),
        ..ClientConfig::default()
    });
    let mut now = Duration::ZERO;
    client.start(now);
    while let [hi, lo, tail @ ..] = rest {
        let n = usize::from(u16::from_be_bytes([*hi, *lo])).min(tail.len());
        let (datagram, next) = tail.split_at(n);
        rest = next;
        if let Ok(msg) = decode(datagram, version, &limits) {
            let _ = encode(&msg, version);
        }
        let _ = client.handle_datagram(now, datagram);
        while client.poll_event().is_some() {}
        while client.poll_transmit(now).is_some() {}
        now += Duration::from_millis(10);
    }
});
