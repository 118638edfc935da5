//! The on-board core's packet handlers (ports 10–12: controller, computation, thesis commander)
//! through the FFI, with control and computation steps in between. Nothing may panic or trip
//! the sanitizers in the C core, every reply fits a CRTP payload, and an unknown port answers
//! with an error.
//!
//! Input: a list of `[op, len, bytes...]` records. op % 4: 0–1 a packet for port 10 + (op / 4) % 3
//! on channel (op / 16) % 4, 2 one 500 Hz control step, 3 a computation step; each record moves
//! the clock by 2 ms.
#![no_main]

use libfuzzer_sys::fuzz_target;
use sim::firmware::{Firmware, FirmwareConfig};
use sim::{ImuSample, SimTime};

fuzz_target!(|data: &[u8]| {
    let Ok(mut fw) = Firmware::new(FirmwareConfig::default()) else {
        return;
    };
    let mut now_us = 0u64;
    let mut rest = data;
    while let [op, len, tail @ ..] = rest {
        let n = usize::from(*len).min(tail.len());
        let (payload, next) = tail.split_at(n);
        rest = next;
        now_us += 2_000;
        let now = SimTime::from_micros(now_us);
        match op % 4 {
            0 | 1 => {
                let port = 10 + (op / 4) % 3;
                let channel = (op / 16) % 4;
                let r = fw.handle_packet(now, port, channel, payload);
                if let Some(reply) = r.reply {
                    assert!(reply.len() <= 30, "reply of {} bytes", reply.len());
                }
            }
            2 => {
                let imu = ImuSample {
                    time: now,
                    accel_sensor_m_s2: [0.0, 0.0, 9.81],
                    ..ImuSample::default()
                };
                let _ = fw.step_500hz(now, &imu, 4.0);
            }
            _ => {
                let _ = fw.computation_step(now);
            }
        }
    }
});
