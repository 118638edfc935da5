//! Arbitrary bytes through every decoder: nothing may panic, and whatever decodes must encode
//! to a canonical form that is stable: encode(decode(canonical)) == canonical. (Bytes, not
//! messages, are compared: telemetry floats may be NaN, which is never equal to itself.)
#![no_main]

use crtp::{Direction, Message};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    for dir in [Direction::Uplink, Direction::Downlink] {
        if let Ok(msg) = Message::decode(dir, data) {
            if let Ok(canonical) = msg.to_bytes() {
                let again = Message::decode(dir, &canonical).expect("re-encoded packet must decode");
                let bytes = again.to_bytes().expect("a decoded packet must encode");
                assert_eq!(bytes, canonical, "encoding is not stable");
            }
        }
    }
    let _ = crtp::usb::parse_in_transfer(data);
    let _ = std::str::from_utf8(data).map(|s| s.parse::<crtp::uri::Uri>());
});
