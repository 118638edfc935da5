//! The session core's plain domain types that the config file also names: the takeoff
//! routine, the geofence and the reaction to stale mocap. They live here, beside the core that
//! uses them; `crate::config` re-exports them and deserializes `[takeoff.<name>]`, `[geofence]`
//! and `safety.on_stale` straight into them (hence the serde derives), so the core never
//! imports the config module. The thesis's takeoff table (the routine's `Default`) is in
//! `crate::config::defaults`, beside the other thesis tables.

use std::time::Duration;

use serde::{Deserialize, Serialize};

/// How old a pose may be before a flying Crazyflie counts its mocap as stale: the default of
/// `safety.mocap_stale_ms` and of [`super::SessionCoreConfig::mocap_stale`], stated once.
pub const DEFAULT_MOCAP_STALE: Duration = Duration::from_millis(200);

/// How long `on_stale = "hold"` holds past [`DEFAULT_MOCAP_STALE`] before it lands: the default
/// of `safety.stale_hold_ms`. The thesis core can hold a position only until its watchdog's
/// fallback, 300 ms after its last position; 200 + 50 = 250 ms starts the landing before
/// that, so the setpoint radiod leaves in the firmware is a descent, never a hold to climb
/// back to if positions return during the fallback.
pub const DEFAULT_STALE_HOLD: Duration = Duration::from_millis(50);

/// `[takeoff.<name>]`: base-thrust steps with the z controller off (thesis 4.1.4.2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TakeoffRoutine {
    /// Every step but the last has an `until`; the last holds its thrust while the z
    /// controller takes over.
    pub steps: Vec<TakeoffStep>,
}

impl TakeoffRoutine {
    /// The thesis's table 4.1: 19000 for 1 s; 54000 until 0.3 m above the floor; 50000 final.
    pub fn table_4_1() -> TakeoffRoutine {
        TakeoffRoutine {
            steps: vec![
                TakeoffStep {
                    base_thrust: 19000,
                    until: Some(Until::ElapsedS(1.0)),
                },
                TakeoffStep {
                    base_thrust: 54000,
                    until: Some(Until::HeightM(0.3)),
                },
                TakeoffStep {
                    base_thrust: 50000,
                    until: None,
                },
            ],
        }
    }
}

/// Table 4.1 ([`TakeoffRoutine::table_4_1`]).
impl Default for TakeoffRoutine {
    fn default() -> Self {
        TakeoffRoutine::table_4_1()
    }
}

/// One takeoff step.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TakeoffStep {
    /// Base thrust, motor-command units (0–65535).
    pub base_thrust: u16,
    /// When to move to the next step; absent on the final step.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub until: Option<Until>,
}

/// `step.until`: `{ elapsed_s = 1.0 }` or `{ height_m = 0.3 }`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum Until {
    /// Seconds since this step began.
    ElapsedS(f64),
    /// Height above the floor, metres, **positive up**. The thesis writes this condition in
    /// its NED frame as `z < −0.3 m`; see [`Until::ned_z_threshold_m`].
    HeightM(f64),
}

impl Until {
    /// For a height condition, the NED `z` the vehicle must go below: `−height_m`. The world
    /// frame has its floor at z = 0 and z up, and NED z is down, so "0.3 m above the floor"
    /// is `z_ned < −0.3`, the thesis's table 4.1 wording.
    pub fn ned_z_threshold_m(self) -> Option<f64> {
        match self {
            Until::HeightM(h) => Some(-h),
            Until::ElapsedS(_) => None,
        }
    }
}

/// `[geofence]`: the allowed box, metres, in the world frame (z up, floor at z = 0; see the
/// session core's module docs for how it relates to NED).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Geofence {
    /// `[x, y, z]` lower corner.
    pub min_m: [f64; 3],
    /// `[x, y, z]` upper corner.
    pub max_m: [f64; 3],
    /// The highest mean speed a go-to and the highest speed a setpoint may ask for, m/s.
    pub max_speed_mps: f64,
    /// A vehicle measured outside the box by more than this (metres, any axis) is acted on
    /// (`on_breach`); commanded points must lie inside the box itself.
    pub margin_m: f64,
    /// What to do then.
    pub on_breach: super::OnBreach,
}

impl Default for Geofence {
    /// 4 m × 4 m centred on the origin, 2.5 m high.
    fn default() -> Self {
        Geofence {
            min_m: [-2.0, -2.0, 0.0],
            max_m: [2.0, 2.0, 2.5],
            max_speed_mps: 1.5,
            margin_m: super::DEFAULT_FENCE_MARGIN_M,
            on_breach: super::OnBreach::default(),
        }
    }
}

impl Geofence {
    /// Whether a world-frame point (z up) is inside the box (bounds included).
    pub fn contains_world(&self, p_m: [f64; 3]) -> bool {
        self.min_m
            .iter()
            .zip(&self.max_m)
            .zip(&p_m)
            .all(|((lo, hi), v)| lo <= v && v <= hi)
    }

    /// Whether an NED point is inside: world = `(x, −y, −z)` of NED.
    pub fn contains_ned(&self, p_ned_m: [f64; 3]) -> bool {
        let [x, y, z] = p_ned_m;
        self.contains_world([x, -y, -z])
    }
}

/// `safety.on_stale`. Either way the firmware's watchdog falls back 300 ms after its last
/// position and cuts the motors at 2 s.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OnStale {
    /// Keep the last setpoint and wait for mocap, for at most `safety.stale_hold_ms`; then
    /// land.
    Hold,
    /// Land where it is.
    Land,
}
