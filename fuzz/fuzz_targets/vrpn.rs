//! Garbage on the VRPN connection: arbitrary TCP bytes in arbitrary chunks and arbitrary UDP
//! datagrams into a client session (radiod's side) and a server session (the emitter's side).
//! Nothing may panic, and the sessions' limits bound what they hold.
//!
//! Input: a list of `[kind, len, bytes...]` records; kind bit 0 picks TCP or UDP, bit 1 the
//! client or the server session.
#![no_main]

use libfuzzer_sys::fuzz_target;
use mocap::vrpn::{SessionConfig, VrpnSession};

fuzz_target!(|data: &[u8]| {
    let mut client = VrpnSession::new(SessionConfig::client());
    let mut server = VrpnSession::new(SessionConfig::server(["cf1", "cf2"]));
    let mut rest = data;
    while let [kind, len, tail @ ..] = rest {
        let n = usize::from(*len).min(tail.len());
        let (bytes, next) = tail.split_at(n);
        rest = next;
        let session = if kind & 2 == 0 {
            &mut client
        } else {
            &mut server
        };
        if kind & 1 == 0 {
            let _ = session.handle_bytes(bytes);
        } else {
            let _ = session.handle_datagram(bytes);
        }
        while session.poll_event().is_some() {}
        while session.poll_transmit().is_some() {}
    }
});
