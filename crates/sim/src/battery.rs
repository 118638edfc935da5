//! A 1S LiPo: open-circuit voltage from state of charge, minus an internal-resistance sag.
//!
//! `V_terminal = OCV(SoC) − I·R_int`, and `dSoC/dt = −I·speedup / (3600·C)`. The OCV curve is a
//! typical 1S LiPo discharge curve at low rate (4.20 V full, a plateau near 3.8 V, a knee below
//! 10 %), with 4.10 V at 90 % so that the default start (SoC 0.9) matches the "charged up to
//! 4.1 V" of thesis §5.3.1; under a hover load the end of a flight reaches the 3.2 V it mentions.
//!
//! The load current of a step is the one computed at the end of the step before (a one-step
//! lag of 1 ms or less) so that voltage and current are never solved simultaneously. The
//! `speedup` factor only scales charge use, so a test can replay a whole flight's discharge in
//! seconds of simulated time without changing the dynamics.

use crate::params::{LipoParams, PowerSource};

/// (SoC, OCV in volts), increasing in SoC.
const OCV_CURVE: [(f64, f64); 12] = [
    (0.00, 3.30),
    (0.05, 3.55),
    (0.10, 3.65),
    (0.20, 3.71),
    (0.30, 3.75),
    (0.40, 3.79),
    (0.50, 3.83),
    (0.60, 3.87),
    (0.70, 3.93),
    (0.80, 4.01),
    (0.90, 4.10),
    (1.00, 4.20),
];

/// OCV at full charge (V), the curve's last point.
const OCV_FULL_V: f64 = 4.20;

/// Volts per unit SoC of each segment of [`OCV_CURVE`], computed at compile time so that the
/// per-step lookup does not divide.
const OCV_SLOPE: [f64; 11] = ocv_slopes();

// Fixed indices 0..=11 into fixed-size arrays, evaluated at compile time: an out-of-range index
// would fail the build, not the run.
#[allow(clippy::indexing_slicing)]
const fn ocv_slopes() -> [f64; 11] {
    let mut out = [0.0; 11];
    let mut i = 0;
    while i < 11 {
        out[i] = (OCV_CURVE[i + 1].1 - OCV_CURVE[i].1) / (OCV_CURVE[i + 1].0 - OCV_CURVE[i].0);
        i += 1;
    }
    out
}

/// The open-circuit voltage at `soc` (clamped to [0, 1]), linearly interpolated.
pub fn open_circuit_voltage_v(soc: f64) -> f64 {
    ocv_from(soc, 0).0
}

/// [`open_circuit_voltage_v`] and the segment of [`OCV_CURVE`] it fell in, trying segment
/// `hint` first: the first segment whose upper end is at or above `soc`, whichever segment the
/// search starts from, so the value is the same bit for bit.
fn ocv_from(soc: f64, hint: usize) -> (f64, usize) {
    let soc = if soc.is_finite() {
        soc.clamp(0.0, 1.0)
    } else {
        0.0
    };
    let upper = |i: usize| OCV_CURVE.get(i + 1).map_or(f64::INFINITY, |p| p.0);
    // The hint holds if `soc` is above every segment before it.
    let mut i = if hint < OCV_SLOPE.len() && (hint == 0 || soc > upper(hint - 1)) {
        hint
    } else {
        0
    };
    while let (Some(&(s0, v0)), Some(&(s1, _)), Some(&slope)) =
        (OCV_CURVE.get(i), OCV_CURVE.get(i + 1), OCV_SLOPE.get(i))
    {
        if soc <= s1 {
            return (v0 + (soc - s0) * slope, i);
        }
        i += 1;
    }
    (OCV_FULL_V, 0)
}

/// Battery settings a world chooses (the pack itself comes from the profile).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BatteryConfig {
    /// State of charge at t = 0, in [0, 1]. Default 0.9 (4.10 V at rest).
    pub initial_soc: f64,
    /// Multiplies the charge drawn; 1.0 is real time. Must be finite and ≥ 0.
    pub discharge_speedup: f64,
}

impl Default for BatteryConfig {
    fn default() -> Self {
        Self {
            initial_soc: 0.9,
            discharge_speedup: 1.0,
        }
    }
}

/// The state of one vehicle's power source.
#[derive(Clone, Debug, PartialEq)]
pub struct Battery {
    source: PowerSource,
    /// mAh per A·s, including the speed-up factor.
    mah_per_amp_second: f64,
    /// 1 / capacity (per mAh); 0 for a bench supply, which never empties.
    inv_capacity_per_mah: f64,
    soc: f64,
    /// [`open_circuit_voltage_v`] of `soc`, kept with it (read several times a step), and the
    /// curve's segment it fell in, where the next step's search starts.
    ocv_v: f64,
    ocv_segment: usize,
    load_current_a: f64,
    charge_used_mah: f64,
    /// An injected fault's extra drop (V, ≥ 0): a damaged cell or a bad connector, as
    /// `sim::fault`'s battery sag applies it. 0 without a fault.
    fault_drop_v: f64,
}

impl Battery {
    pub fn new(source: PowerSource, config: &BatteryConfig) -> Self {
        let soc = if config.initial_soc.is_finite() {
            config.initial_soc.clamp(0.0, 1.0)
        } else {
            1.0
        };
        let speedup = if config.discharge_speedup.is_finite() {
            config.discharge_speedup.max(0.0)
        } else {
            1.0
        };
        let inv_capacity_per_mah = match source {
            PowerSource::Lipo(l) if l.capacity_mah > 0.0 => 1.0 / l.capacity_mah,
            _ => 0.0,
        };
        let (ocv_v, ocv_segment) = ocv_from(soc, 0);
        Self {
            source,
            mah_per_amp_second: speedup * (1000.0 / 3600.0),
            inv_capacity_per_mah,
            soc,
            ocv_v,
            ocv_segment,
            load_current_a: 0.0,
            charge_used_mah: 0.0,
            fault_drop_v: 0.0,
        }
    }

    /// Sets the injected fault's extra voltage drop (V) on the terminal voltage, for a bench
    /// supply too; non-finite or negative values are 0. The charge is not affected: the sag
    /// is gone when the fault ends.
    pub fn set_fault_drop_v(&mut self, drop_v: f64) {
        self.fault_drop_v = if drop_v.is_finite() {
            drop_v.max(0.0)
        } else {
            0.0
        };
    }

    /// The injected fault's extra drop now (V).
    pub fn fault_drop_v(&self) -> f64 {
        self.fault_drop_v
    }

    /// Terminal voltage under the last load (V), never negative.
    pub fn terminal_voltage_v(&self) -> f64 {
        let v = match self.source {
            PowerSource::Bench { voltage_v } => voltage_v,
            PowerSource::Lipo(LipoParams {
                internal_resistance_ohm,
                ..
            }) => self.ocv_v - self.load_current_a * internal_resistance_ohm,
        };
        (v - self.fault_drop_v).max(0.0)
    }

    /// Open-circuit voltage (V): what a voltmeter shows with the motors off.
    pub fn open_circuit_voltage_v(&self) -> f64 {
        match self.source {
            PowerSource::Bench { voltage_v } => voltage_v,
            PowerSource::Lipo(_) => self.ocv_v,
        }
    }

    pub fn state_of_charge(&self) -> f64 {
        self.soc
    }

    pub fn load_current_a(&self) -> f64 {
        self.load_current_a
    }

    /// Charge drawn so far (mAh, after the speed-up factor).
    pub fn charge_used_mah(&self) -> f64 {
        self.charge_used_mah
    }

    /// Draws `current_a` (clamped to ≥ 0; the ESCs cannot charge the pack) for `dt_s`.
    pub fn draw(&mut self, current_a: f64, dt_s: f64) {
        let current_a = if current_a.is_finite() {
            current_a.max(0.0)
        } else {
            0.0
        };
        self.load_current_a = current_a;
        let used_mah = current_a * dt_s * self.mah_per_amp_second;
        self.charge_used_mah += used_mah;
        // A multiply, not a division: this runs every step for every vehicle.
        self.soc = (self.soc - used_mah * self.inv_capacity_per_mah).max(0.0);
        (self.ocv_v, self.ocv_segment) = ocv_from(self.soc, self.ocv_segment);
    }

    /// Every float of the state (SoC, load current, charge used), for hashing.
    pub fn state_words(&self) -> [f64; 3] {
        [self.soc, self.load_current_a, self.charge_used_mah]
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_search_from_any_segment_finds_the_value_of_the_full_search() {
        // The value the loop from the first segment gives, whatever segment the cached search
        // starts from: below, in or above the right one, at the knots and between them.
        let reference = |soc: f64| {
            let soc = if soc.is_finite() {
                soc.clamp(0.0, 1.0)
            } else {
                0.0
            };
            let i = super::OCV_CURVE
                .windows(2)
                .position(|w| soc <= w[1].0)
                .unwrap();
            let (s0, v0) = super::OCV_CURVE[i];
            v0 + (soc - s0) * super::OCV_SLOPE[i]
        };
        let socs = (0..=1000).map(|k| f64::from(k) / 1000.0).chain([
            -0.5,
            1.5,
            f64::NAN,
            f64::INFINITY,
            0.05 + 1e-17,
            0.9 - 1e-16,
        ]);
        for soc in socs {
            for hint in 0..14 {
                let (v, _) = super::ocv_from(soc, hint);
                assert_eq!(
                    v.to_bits(),
                    reference(soc).to_bits(),
                    "soc {soc}, hint {hint}"
                );
            }
        }
    }

    use super::*;
    use crate::params::THESIS_240MAH;

    #[test]
    fn ocv_curve_is_monotone_and_clamped() {
        assert_eq!(OCV_CURVE.last().map(|p| p.1), Some(OCV_FULL_V));
        let mut last = 0.0;
        for i in 0..=100 {
            let v = open_circuit_voltage_v(f64::from(i) / 100.0);
            assert!(v >= last);
            last = v;
        }
        assert_eq!(open_circuit_voltage_v(-1.0), 3.30);
        assert_eq!(open_circuit_voltage_v(2.0), 4.20);
        assert_eq!(open_circuit_voltage_v(f64::NAN), 3.30);
        assert!((open_circuit_voltage_v(0.9) - 4.10).abs() < 1e-12);
    }

    #[test]
    fn sag_under_load_and_a_flight_from_4v1_to_3v2() {
        let mut b = Battery::new(THESIS_240MAH.power, &BatteryConfig::default());
        assert!((b.terminal_voltage_v() - 4.10).abs() < 1e-9, "rest voltage");
        // The thesis vehicle hovers on ≈ 9.94 W of battery power (4 motors × 1.006 A at
        // u·V = 2.469 V; see powertrain tests), so the current rises as the voltage falls.
        let hover_power_w = 9.94;
        let dt = 0.001;
        let mut t = 0.0;
        let mut first_loaded = None;
        while b.terminal_voltage_v() > 3.2 && t < 1000.0 {
            let v = b.terminal_voltage_v().max(1.0);
            b.draw(hover_power_w / v, dt);
            first_loaded.get_or_insert(b.terminal_voltage_v());
            t += dt;
        }
        let first = first_loaded.unwrap();
        // Immediate sag on load: ≈ 2.4 A × 0.1 Ω.
        assert!(first < 3.9 && first > 3.8, "loaded start {first}");
        // The flight ends (3.2 V under load) after a plausible Crazyflie flight time.
        assert!(t > 180.0 && t < 400.0, "flight time {t} s");
        assert!(b.state_of_charge() < 0.1);
        // Removing the load brings the rest voltage back above 3.2 V: the sag is resistive.
        b.draw(0.0, dt);
        assert!(b.terminal_voltage_v() > 3.3);
    }

    #[test]
    fn speedup_scales_charge_only() {
        let cfg = BatteryConfig {
            initial_soc: 1.0,
            discharge_speedup: 60.0,
        };
        let mut b = Battery::new(THESIS_240MAH.power, &cfg);
        for _ in 0..1000 {
            b.draw(2.4, 0.001);
        }
        // 2.4 A for 1 s × 60 = 40 mAh of 240.
        assert!((b.charge_used_mah() - 40.0).abs() < 1e-9);
        assert!((b.state_of_charge() - (1.0 - 40.0 / 240.0)).abs() < 1e-9);
    }

    #[test]
    fn a_fault_drop_lowers_the_terminal_voltage_until_it_is_cleared() {
        let mut b = Battery::new(THESIS_240MAH.power, &BatteryConfig::default());
        let rest = b.terminal_voltage_v();
        b.set_fault_drop_v(1.2);
        assert!((b.terminal_voltage_v() - (rest - 1.2)).abs() < 1e-12);
        assert_eq!(b.open_circuit_voltage_v(), rest, "the charge is untouched");
        b.set_fault_drop_v(10.0);
        assert_eq!(b.terminal_voltage_v(), 0.0, "never negative");
        b.set_fault_drop_v(f64::NAN);
        assert_eq!(b.terminal_voltage_v(), rest);
    }

    #[test]
    fn bench_supply_is_stiff() {
        let mut b = Battery::new(
            PowerSource::Bench { voltage_v: 3.7 },
            &BatteryConfig::default(),
        );
        b.draw(5.0, 1.0);
        assert_eq!(b.terminal_voltage_v(), 3.7);
    }
}
