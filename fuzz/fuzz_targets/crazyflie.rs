//! Arbitrary uplink traffic into a simulated Crazyflie flying the C core: nothing may panic,
//! the TX queue stays bounded, and time keeps moving. Each input is a list of
//! `[kind, len, bytes...]` records: kind 0 is a radio exchange (Safelink included), 1 a
//! broadcast, 2 a full-duplex packet, 3 advances the clock by `len` ms. An input steps the
//! vehicle at most `MAX_STEPS` times (5 s of flight at 500 Hz: past the 300 ms fallback and the
//! 2 s cut): without the bound a long input stepped the C core about 100 000 times, and the
//! target ran at about 450 inputs/s.
#![no_main]

use libfuzzer_sys::fuzz_target;
use sim::crazyflie::{Crazyflie, CrazyflieConfig, TX_QUEUE_CAPACITY};
use sim::firmware::{Firmware, FirmwareConfig};
use sim::{ImuSample, SimTime};

const MAX_STEPS: usize = 2500;

fuzz_target!(|data: &[u8]| {
    let Ok(fw) = Firmware::new(FirmwareConfig::default()) else {
        return;
    };
    let mut cf = Crazyflie::new(CrazyflieConfig::default(), Box::new(fw));
    let mut now_ms = 0u64;
    let mut steps_left = MAX_STEPS;
    let mut rest = data;
    while let [kind, len, tail @ ..] = rest {
        let n = usize::from(*len).min(tail.len()).min(40);
        let (pkt, next) = tail.split_at(n);
        rest = next;
        let now = SimTime::from_millis(now_ms);
        match kind % 4 {
            0 => {
                let _ = cf.exchange(now, pkt);
            }
            1 => cf.broadcast(now, pkt),
            2 => cf.handle_uplink(now, pkt),
            _ => {
                let steps = usize::from(*len).min(50).min(steps_left);
                steps_left -= steps;
                for _ in 0..steps {
                    now_ms += 2;
                    let t = SimTime::from_millis(now_ms);
                    let imu = ImuSample {
                        time: t,
                        accel_sensor_m_s2: [0.0, 0.0, 9.81],
                        ..ImuSample::default()
                    };
                    let _ = cf.step(t, Some(&imu), 4.0);
                }
            }
        }
        assert!(cf.tx_len() <= TX_QUEUE_CAPACITY);
    }
});
