//! Step-response figures of a recorded trajectory: rise time (10–90 %), overshoot and settling
//! time (2 % band), measured from the step's start. Pure functions over samples (simulated
//! time, never wall time).

/// Figures of one step response. Fractions and times are `None` when the response never got
/// there within the record.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct StepMetrics {
    /// From first crossing 10 % to first crossing 90 % of the step (s).
    pub rise_time_s: Option<f64>,
    /// Largest excursion past the target, as a fraction of the step size (0 if none).
    pub overshoot: f64,
    /// From the step's start until the response stays within ±2 % of the step size (s).
    pub settling_time_s: Option<f64>,
    /// The same with a ±5 % band (±2.5 cm on a 0.5 m step: above the hover wander that mocap
    /// noise and IMU bias leave, which a 1 cm band does not clear).
    pub settling_time_5pct_s: Option<f64>,
    /// |final value − target| / step size, at the last sample.
    pub final_error: f64,
}

/// Metrics of `samples` = (time s, value) for a step from `initial` to `target` at `t_step_s`.
/// Samples before `t_step_s` are ignored. A zero-size step gives all-`None` figures.
pub fn step_metrics(
    samples: &[(f64, f64)],
    t_step_s: f64,
    initial: f64,
    target: f64,
) -> StepMetrics {
    let size = target - initial;
    if size == 0.0 || !size.is_finite() {
        return StepMetrics::default();
    }
    // Progress along the step: 0 at the start, 1 at the target, whatever the sign.
    let frac = |v: f64| (v - initial) / size;
    let after = samples.iter().filter(|(t, _)| *t >= t_step_s);
    let (mut t10, mut t90) = (None, None);
    let mut overshoot: f64 = 0.0;
    let mut last_outside = None;
    let mut last_outside_5 = None;
    let mut last = None;
    for &(t, v) in after {
        let f = frac(v);
        if t10.is_none() && f >= 0.1 {
            t10 = Some(t);
        }
        if t90.is_none() && f >= 0.9 {
            t90 = Some(t);
        }
        overshoot = overshoot.max(f - 1.0);
        if (f - 1.0).abs() > 0.02 {
            last_outside = Some(t);
        }
        if (f - 1.0).abs() > 0.05 {
            last_outside_5 = Some(t);
        }
        last = Some((t, f));
    }
    let settled = |outside: Option<f64>| match (last, outside) {
        (None, _) => None,
        (Some(_), None) => Some(0.0),
        // Still outside at the end of the record: never settled.
        (Some((tl, _)), Some(to)) if to >= tl => None,
        (Some(_), Some(to)) => Some(to - t_step_s),
    };
    let settling_time_s = settled(last_outside);
    let settling_time_5pct_s = settled(last_outside_5);
    StepMetrics {
        rise_time_s: t10.zip(t90).map(|(a, b)| b - a),
        overshoot,
        settling_time_s,
        settling_time_5pct_s,
        final_error: last.map_or(f64::NAN, |(_, f)| (f - 1.0).abs()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_order_step() {
        // 1 − e^{−t/τ}: rise 10→90 % is τ·ln 9, settling 2 % is τ·ln 50, no overshoot.
        let tau = 0.5;
        let s: Vec<_> = (0..10_000)
            .map(|i| {
                let t = i as f64 * 1e-3;
                (t, 2.0 - 1.0 * (-t / tau).exp())
            })
            .collect();
        let m = step_metrics(&s, 0.0, 1.0, 2.0);
        assert!((m.rise_time_s.unwrap() - tau * 9f64.ln()).abs() < 2e-3);
        assert!((m.settling_time_s.unwrap() - tau * 50f64.ln()).abs() < 2e-3);
        assert_eq!(m.overshoot, 0.0);
    }

    #[test]
    fn negative_step_and_overshoot() {
        let s = [
            (0.0, 0.0),
            (1.0, -0.6),
            (2.0, -1.2),
            (3.0, -1.0),
            (4.0, -1.0),
        ];
        let m = step_metrics(&s, 0.0, 0.0, -1.0);
        assert!((m.overshoot - 0.2).abs() < 1e-12);
        assert_eq!(m.settling_time_s, Some(2.0));
        assert_eq!(step_metrics(&s, 0.0, 1.0, 1.0), StepMetrics::default());
    }
}
