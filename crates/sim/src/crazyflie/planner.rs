//! The high-level commander's trajectory generator: quintic ("minimum-jerk") segments in
//! position and yaw with zero velocity and acceleration at both ends, so a takeoff, go-to or
//! landing never asks the position controller for a step.
//!
//! Positions here are in cflib's frame (ENU: x forward, y left, z up), yaw in radians
//! counter-clockwise seen from above; the vehicle converts to the core's NED.

use crate::time::SimTime;

/// What a finished segment leaves the vehicle doing.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Finish {
    /// Hold the end point (takeoff, go-to).
    Hold,
    /// Motors off at the end (landing).
    MotorsOff,
}

/// One smooth segment from `start` to `end` over `duration_ns`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Segment {
    pub t0: SimTime,
    pub duration_ns: u64,
    pub start: [f64; 4],
    pub end: [f64; 4],
    pub finish: Finish,
    /// Constant speed instead of the quintic (the HLC go-to's `linear` flag): the position is
    /// continuous, the velocity steps at both ends.
    pub linear: bool,
}

/// Position and its first two derivatives along one segment at one time.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Sample {
    /// x, y, z (m), yaw (rad).
    pub pos: [f64; 4],
    pub vel: [f64; 4],
    pub acc: [f64; 4],
    pub finished: bool,
}

/// Shortest-arc difference `b − a` of two angles, in (−π, π].
pub fn angle_diff(a: f64, b: f64) -> f64 {
    let d = (b - a).rem_euclid(core::f64::consts::TAU);
    if d > core::f64::consts::PI {
        d - core::f64::consts::TAU
    } else {
        d
    }
}

impl Segment {
    /// A segment; a non-finite or non-positive duration becomes the shortest one (10 ms), so
    /// bad input still yields a bounded, smooth-enough motion instead of an error mid-flight.
    pub fn new(
        t0: SimTime,
        duration_s: f64,
        start: [f64; 4],
        end: [f64; 4],
        finish: Finish,
    ) -> Self {
        let d = if duration_s.is_finite() && duration_s > 0.01 {
            duration_s.min(3600.0)
        } else {
            0.01
        };
        // Yaw takes the short way round.
        let mut end = end;
        end[3] = start[3] + angle_diff(start[3], end[3]);
        Self {
            t0,
            duration_ns: (d * 1e9) as u64,
            start,
            end,
            finish,
            linear: false,
        }
    }

    /// The same segment at constant speed.
    pub fn linear(self) -> Self {
        Self {
            linear: true,
            ..self
        }
    }

    pub fn sample(&self, now: SimTime) -> Sample {
        let dt_ns = now.as_nanos().saturating_sub(self.t0.as_nanos());
        let big_t = self.duration_ns as f64 * 1e-9;
        let s = (dt_ns as f64 / self.duration_ns as f64).clamp(0.0, 1.0);
        // p(s) = 10 s³ − 15 s⁴ + 6 s⁵, and its derivatives with respect to time.
        let s2 = s * s;
        let s3 = s2 * s;
        let (p, dp, ddp) = if self.linear {
            let moving = if s < 1.0 { 1.0 / big_t } else { 0.0 };
            (s, moving, 0.0)
        } else {
            (
                s3 * (10.0 - 15.0 * s + 6.0 * s2),
                30.0 * s2 * (1.0 - s) * (1.0 - s) / big_t,
                60.0 * s * (1.0 - s) * (1.0 - 2.0 * s) / (big_t * big_t),
            )
        };
        let mut out = Sample {
            finished: dt_ns >= self.duration_ns,
            ..Sample::default()
        };
        for (i, (a, b)) in self.start.iter().zip(self.end).enumerate() {
            let d = b - a;
            if let (Some(x), Some(v), Some(ac)) =
                (out.pos.get_mut(i), out.vel.get_mut(i), out.acc.get_mut(i))
            {
                *x = a + d * p;
                *v = d * dp;
                *ac = d * ddp;
            }
        }
        out
    }
}
