//! Golden vectors from a real peer: what libmotioncapture's VRPN client (VRPN 07.38) sent to
//! our emitter, captured on loopback (see `tests/data/README.md`).

use mocap::vrpn::{decode_message, system, types, SessionConfig, VrpnEvent, VrpnSession};
use proptest::prelude::*;

const CALLBACK: &[u8] = include_bytes!("data/libmotioncapture_vrpn_client_callback.bin");
const TCP_ONLY: &[u8] = include_bytes!("data/libmotioncapture_vrpn_client_tcp.bin");

struct Seen {
    events: Vec<VrpnEvent>,
    pongs: usize,
}

fn feed(capture: &[u8], chunk: usize) -> Seen {
    let mut s = VrpnSession::new(SessionConfig::server(["cf1", "cf2"]));
    for c in capture.chunks(chunk.max(1)) {
        s.handle_bytes(c).unwrap();
    }
    let events = std::iter::from_fn(|| s.poll_event()).collect();
    let out: Vec<u8> = std::iter::from_fn(|| s.poll_transmit())
        .flat_map(|t| t.bytes)
        .collect();
    // Find which of our type ids is the pong, then count pong messages.
    let mut rest = &out[24..]; // our cookie
    let mut pong_id = None;
    let mut pongs = 0;
    while let Some((m, n)) = decode_message(rest, 1 << 16).unwrap() {
        if m.header.type_id == system::TYPE_DESCRIPTION
            && mocap::vrpn::decode_description(m.payload, "type", 99).unwrap() == types::PONG
        {
            pong_id = Some(m.header.sender);
        } else if Some(m.header.type_id) == pong_id {
            pongs += 1;
        }
        rest = &rest[n..];
    }
    assert!(rest.is_empty());
    assert_eq!(s.stats().rejected, 0);
    assert_eq!(s.stats().unknown_type, 0);
    Seen { events, pongs }
}

fn senders(events: &[VrpnEvent]) -> Vec<&str> {
    events
        .iter()
        .filter_map(|e| match e {
            VrpnEvent::RemoteSender(n) => Some(n.as_str()),
            _ => None,
        })
        .collect()
}

#[test]
fn callback_style_client_handshake() {
    let seen = feed(CALLBACK, usize::MAX);
    assert_eq!(
        seen.events[0],
        VrpnEvent::Connected {
            peer_log_mode: 0,
            minor_mismatch: true // 07.38 vs our 07.35
        }
    );
    assert!(matches!(
        &seen.events[1],
        VrpnEvent::PeerUdp { host, port } if host == "127.0.0.1" && *port == 32814
    ));
    assert_eq!(senders(&seen.events), vec!["VRPN Control", "cf1", "cf2"]);
    assert_eq!(seen.pongs, 2, "both pings answered");
}

#[test]
fn tcp_only_client_handshake() {
    let seen = feed(TCP_ONLY, usize::MAX);
    assert!(!seen
        .events
        .iter()
        .any(|e| matches!(e, VrpnEvent::PeerUdp { .. })));
    assert_eq!(senders(&seen.events), vec!["VRPN Control", "cf1", "cf2"]);
    assert_eq!(seen.pongs, 2);
}

proptest! {
    #[test]
    fn real_capture_chunked_anywhere(chunk in 1usize..300, tcp in any::<bool>()) {
        let capture = if tcp { TCP_ONLY } else { CALLBACK };
        let whole = feed(capture, usize::MAX);
        let chunked = feed(capture, chunk);
        prop_assert_eq!(whole.events, chunked.events);
        prop_assert_eq!(whole.pongs, chunked.pongs);
    }
}
