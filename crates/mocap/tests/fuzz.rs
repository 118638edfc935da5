//! Fuzz-style properties: arbitrary (and adversarially shaped) bytes never panic any decoder or
//! state machine, and every refusal is a typed error.

use std::time::Duration;

use mocap::natnet::{self, decode, id, ClientConfig, Limits, NatNetClient, Version};
use mocap::vrpn::{self, encode_cookie, LobRequest, SessionConfig, VrpnSession};
use proptest::prelude::*;

const VERSIONS: [Version; 5] = [
    Version::V3_0,
    Version::V3_1,
    Version::V4_0,
    Version::V4_1,
    Version::new(2, 9),
];

/// A NatNet packet with a plausible header (so the payload parsers are reached) and a random
/// payload, with the declared length sometimes lying.
fn natnet_packet() -> impl Strategy<Value = Vec<u8>> {
    (
        prop_oneof![
            Just(id::NAT_FRAMEOFDATA),
            Just(id::NAT_MODELDEF),
            Just(id::NAT_SERVERINFO),
            Just(id::NAT_CONNECT),
            any::<u16>()
        ],
        prop::collection::vec(any::<u8>(), 0..600),
        any::<Option<u16>>(),
    )
        .prop_map(|(msg_id, payload, lie)| {
            let len = lie.unwrap_or(payload.len() as u16);
            let mut p = msg_id.to_le_bytes().to_vec();
            p.extend(len.to_le_bytes());
            p.extend(payload);
            p
        })
}

/// Small integers in count positions make deep parses likely: a payload of mostly tiny i32s.
fn natnet_structured() -> impl Strategy<Value = Vec<u8>> {
    (
        prop_oneof![Just(id::NAT_FRAMEOFDATA), Just(id::NAT_MODELDEF)],
        prop::collection::vec(prop_oneof![0i32..4, any::<i32>()], 0..120),
    )
        .prop_map(|(msg_id, words)| {
            let payload: Vec<u8> = words.iter().flat_map(|w| w.to_le_bytes()).collect();
            let mut p = msg_id.to_le_bytes().to_vec();
            p.extend((payload.len() as u16).to_le_bytes());
            p.extend(payload);
            p
        })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(2000))]

    #[test]
    fn natnet_decode_never_panics(bytes in prop::collection::vec(any::<u8>(), 0..700)) {
        for v in VERSIONS {
            let _ = decode(&bytes, v, &Limits::default());
        }
    }

    #[test]
    fn natnet_decode_shaped_never_panics(p in prop_oneof![natnet_packet(), natnet_structured()]) {
        for v in VERSIONS {
            let _ = decode(&p, v, &Limits::default());
        }
    }

    #[test]
    fn natnet_client_never_panics(packets in prop::collection::vec(natnet_packet(), 0..8)) {
        let mut c = NatNetClient::new(ClientConfig::default());
        c.start(Duration::ZERO);
        for (i, p) in packets.iter().enumerate() {
            let now = Duration::from_millis(i as u64 * 300);
            let _ = c.handle_datagram(now, p);
            while c.poll_transmit(now).is_some() {}
            while c.poll_event().is_some() {}
        }
    }

    #[test]
    fn vrpn_session_never_panics(
        bytes in prop::collection::vec(any::<u8>(), 0..2000),
        split in 0usize..2000,
        with_cookie in any::<bool>(),
        server in any::<bool>(),
    ) {
        let cfg = if server { SessionConfig::server(["cf1"]) } else { SessionConfig::client() };
        let mut s = VrpnSession::new(cfg);
        if with_cookie {
            s.handle_bytes(&encode_cookie(0)).unwrap();
        }
        let (a, b) = bytes.split_at(split.min(bytes.len()));
        let _ = s.handle_bytes(a);
        let _ = s.handle_bytes(b);
        let _ = s.handle_datagram(&bytes);
        while s.poll_transmit().is_some() {}
        while s.poll_event().is_some() {}
    }

    /// Well-framed messages with random types, senders and payloads (the dispatch paths).
    #[test]
    fn vrpn_framed_garbage_never_panics(
        msgs in prop::collection::vec(
            (-6i32..8, -2i32..4, prop::collection::vec(any::<u8>(), 0..80)),
            0..24,
        ),
    ) {
        let mut s = VrpnSession::new(SessionConfig::server(["cf1"]));
        s.handle_bytes(&encode_cookie(0)).unwrap();
        for (t, sender, payload) in msgs {
            let m = vrpn::encode_message(vrpn::VrpnTime::default(), sender, t, &payload);
            prop_assert!(s.handle_bytes(&m).is_ok(), "framing is valid, so never fatal");
        }
        while s.poll_transmit().is_some() {}
        while s.poll_event().is_some() {}
    }

    #[test]
    fn lob_and_helpers_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..200)) {
        let _ = LobRequest::decode(&bytes);
        let _ = vrpn::check_cookie(&bytes);
        let _ = vrpn::decode_message(&bytes, 1 << 16);
        let _ = vrpn::decode_description(&bytes, "x", 99);
        let _ = vrpn::PosQuat::decode(&bytes);
    }
}

#[test]
fn huge_declared_counts_do_not_allocate() {
    // 4 billion markers declared in a 12-byte payload must fail fast, not reserve memory.
    let mut p = id::NAT_FRAMEOFDATA.to_le_bytes().to_vec();
    p.extend(12u16.to_le_bytes());
    p.extend(1i32.to_le_bytes());
    p.extend(0i32.to_le_bytes());
    p.extend(i32::MAX.to_le_bytes());
    let r = decode(&p, Version::V3_1, &Limits::default());
    assert!(matches!(
        r,
        Err(natnet::NatNetError::TooMany { .. } | natnet::NatNetError::Truncated { .. })
    ));
}
