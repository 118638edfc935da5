//! The thesis's numbers, as config defaults.
//!
//! - PID: table 7.1 (the same values the startup log of figure 4.1 sends, except yaw-angle
//!   k_i, where the table's 0.0 is used, as in `docs/firmware.md`).
//! - SGSF: K_s and K_i of section 7.2.3 in the firmware's default form (`firmware/core/src/
//!   sgsf.c`): columns `[u v w p q r x y z φ θ ψ]` (thesis-errata item 3), and K_i(u_A, φ) =
//!   −1000 rather than the printed +1000, which `docs/firmware.md` shows is unstable by Routh.
//!
//! Each table is also its type's `Default`. The takeoff of table 4.1 is
//! [`TakeoffRoutine::table_4_1`](crate::fleet::core::TakeoffRoutine::table_4_1), beside its type.

pub use super::schema::{computation_rate_hz, stale_ms};
use super::schema::{PidGains, PidTable, SgsfGains};

const fn g(kp: f64, ki: f64, kd: f64, i_limit: f64) -> PidGains {
    PidGains {
        kp,
        ki,
        kd,
        i_limit,
    }
}

/// Table 7.1, by loop.
pub fn pid_table_7_1() -> PidTable {
    PidTable {
        x: g(-20.0, -1.0, -22.0, 40.0),
        y: g(20.0, 1.0, 22.0, 40.0),
        z: g(-10000.0, -2000.0, -15000.0, 10000.0),
        roll: g(6.0, 1.0, 0.0, 20.0),
        pitch: g(6.0, 1.0, 0.0, 20.0),
        yaw: g(6.0, 0.0, 0.35, 360.0),
        roll_rate: g(250.0, 500.0, 2.5, 33.3),
        pitch_rate: g(250.0, 500.0, 2.5, 33.3),
        yaw_rate: g(70.0, 16.7, 0.0, 166.7),
    }
}

/// Column of each state in a 12-wide SGSF row.
mod col {
    pub(super) const U: usize = 0;
    pub(super) const V: usize = 1;
    pub(super) const W: usize = 2;
    pub(super) const P: usize = 3;
    pub(super) const Q: usize = 4;
    pub(super) const R: usize = 5;
    pub(super) const X: usize = 6;
    pub(super) const Y: usize = 7;
    pub(super) const Z: usize = 8;
    pub(super) const PHI: usize = 9;
    pub(super) const THETA: usize = 10;
    pub(super) const PSI: usize = 11;
}

fn row(entries: &[(usize, f64)]) -> Vec<f64> {
    let mut r = vec![0.0; 12];
    for &(c, v) in entries {
        if let Some(slot) = r.get_mut(c) {
            *slot = v;
        }
    }
    r
}

/// K_s and K_i, rows `u_T, u_A, u_E, u_R`.
pub fn sgsf_thesis() -> SgsfGains {
    use col::*;
    SgsfGains {
        k_s: vec![
            row(&[(W, -8345.0), (Z, -18000.0)]),
            row(&[(V, 1500.0), (P, 2400.0), (Y, 5119.0), (PHI, 8173.0)]),
            row(&[(U, -1500.0), (Q, 2340.0), (X, -5000.0), (THETA, 6825.0)]),
            row(&[(R, 5952.0), (PSI, 40000.0)]),
        ],
        k_i: vec![
            row(&[(Z, 5000.0)]),
            row(&[(Y, -1000.0), (PHI, -1000.0)]),
            row(&[(X, 1000.0), (THETA, -1000.0)]),
            row(&[(PSI, -500.0)]),
        ],
    }
}

impl Default for PidTable {
    fn default() -> Self {
        pid_table_7_1()
    }
}

impl Default for SgsfGains {
    fn default() -> Self {
        sgsf_thesis()
    }
}
