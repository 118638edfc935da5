//! Centralised range-only localization: the baseline the distributed estimator of thesis
//! chapter 8 is compared against (`docs/localization.md`, "Bias estimation").
//!
//! The method is R-LS, the range least-squares estimate of Beck, Stoica and Li ("Exact and
//! approximate solutions of source localization problems", IEEE Trans. Signal Processing 56(5),
//! 2008), which is also the problem of the thesis's eq. 8.1, here with an optional unknown
//! bias shared by every range:
//!
//! ```text
//! minimise over p (and b)   Σ_k ( r_k − ‖p − s_k‖ − b )²
//! ```
//!
//! where `s_k` is where the sensor was when it measured `r_k`. All ranges of a run go in at
//! once (a batch, not a filter): a sensor that moved contributes one row per position.
//!
//! The cost is not convex. It is minimised by Levenberg–Marquardt (Gauss–Newton with an
//! adaptive damping μ·I on the normal matrix) from several starts: the sensors' centroid,
//! and the centroid moved 1 m each way along the normal of the sensors' best-fit plane, since a
//! target off a (nearly) planar layout has a mirror image across it that fits (nearly) as
//! well. The start with the lowest cost wins. It is not [`crate::fit::levenberg_marquardt`]:
//! that one refuses a fit whose `JᵀJ` is singular at the solution (no covariance), and the
//! planar static layout of the experiment is exactly such a case, where the answer is still
//! wanted, with [`RangeFit::conditioning`] saying how weakly it is determined. The Jacobian
//! here is analytic.
//!
//! # Invariants
//! - No IO, no clock, no randomness: the same ranges give the same fit bit for bit.
//! - Bounded: at most [`MAX_ITERATIONS`] iterations per start, three starts.
//! - Bad input (too few ranges, a non-finite value, a negative range) is a typed error.
//! - The fit reports how well the geometry determines it ([`RangeFit::conditioning`]): a
//!   planar layout with the target in its plane leaves the out-of-plane direction determined
//!   only to second order, and the number says so instead of a panic or an error.

use nalgebra::{DMatrix, Matrix3, SMatrix, SVector, SymmetricEigen, Vector3};
use thiserror::Error;

/// Iterations per start before [`RangeFitError::NoConvergence`].
pub const MAX_ITERATIONS: usize = 500;
/// The fit has converged when a step moves the solution by less than this (m).
pub const STEP_TOLERANCE_M: f64 = 1e-10;

/// One range and where the sensor was when it took it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RangeSample {
    /// The sensor's position (m, any right-handed frame; NED in this project).
    pub sensor_m: [f64; 3],
    /// The measured distance to the target (m), bias and noise included.
    pub range_m: f64,
}

/// What the fit solves for besides the position.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BiasModel {
    /// Ranges are unbiased: the plain R-LS of eq. 8.1.
    None,
    /// Every range carries the same unknown constant bias.
    Shared,
}

/// The result.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RangeFit {
    /// The target's estimated position (m).
    pub position_m: [f64; 3],
    /// The estimated bias (m); 0 for [`BiasModel::None`].
    pub bias_m: f64,
    /// Root mean square of the residuals `r_k − ‖p − s_k‖ − b` at the solution (m).
    pub rms_residual_m: f64,
    /// Smallest over largest eigenvalue of the Gauss–Newton normal matrix `JᵀJ` at the
    /// solution: near 0, some direction of the solution is (to first order) not determined by
    /// the ranges.
    pub conditioning: f64,
    /// Iterations of the winning start.
    pub iterations: usize,
}

#[derive(Debug, Clone, PartialEq, Error)]
pub enum RangeFitError {
    #[error("{got} ranges; the model needs at least {need}")]
    TooFewRanges { got: usize, need: usize },
    #[error("range {index} is not a finite value >= 0 or has a non-finite sensor position")]
    BadRange { index: usize },
    #[error("no start converged within {MAX_ITERATIONS} iterations")]
    NoConvergence,
}

/// Fits the target's position (and the bias) to `samples` (see the module docs).
pub fn fit(samples: &[RangeSample], model: BiasModel) -> Result<RangeFit, RangeFitError> {
    let need = match model {
        BiasModel::None => 3,
        BiasModel::Shared => 4,
    };
    if samples.len() < need {
        return Err(RangeFitError::TooFewRanges {
            got: samples.len(),
            need,
        });
    }
    for (index, s) in samples.iter().enumerate() {
        if !(s.range_m.is_finite() && s.range_m >= 0.0 && s.sensor_m.iter().all(|v| v.is_finite()))
        {
            return Err(RangeFitError::BadRange { index });
        }
    }
    let sensors: Vec<Vector3<f64>> = samples.iter().map(|s| Vector3::from(s.sensor_m)).collect();
    let starts = starts(&sensors);
    let best = match model {
        BiasModel::None => best_of::<3>(samples, &starts),
        BiasModel::Shared => best_of::<4>(samples, &starts),
    };
    best.ok_or(RangeFitError::NoConvergence)
}

/// The centroid, and 1 m each way along the normal of the best-fit plane.
fn starts(sensors: &[Vector3<f64>]) -> [Vector3<f64>; 3] {
    #[allow(clippy::cast_precision_loss)] // a count of at most a few million ranges
    let n = sensors.len() as f64;
    let c = sensors.iter().sum::<Vector3<f64>>() / n;
    let scatter: Matrix3<f64> = sensors.iter().map(|s| (s - c) * (s - c).transpose()).sum();
    let eig = SymmetricEigen::new(scatter);
    let normal = eig.eigenvalues.imin();
    let nv: Vector3<f64> = eig.eigenvectors.column(normal).into_owned();
    [c, c + nv, c - nv]
}

fn best_of<const D: usize>(samples: &[RangeSample], starts: &[Vector3<f64>]) -> Option<RangeFit> {
    let mut best: Option<(f64, RangeFit)> = None;
    for s in starts {
        let mut x = SVector::<f64, D>::zeros();
        for i in 0..3 {
            x[i] = s[i];
        }
        if let Some((cost, f)) = levenberg_marquardt::<D>(samples, x) {
            if best.as_ref().is_none_or(|(c, _)| cost < *c) {
                best = Some((cost, f));
            }
        }
    }
    best.map(|(_, f)| f)
}

/// Residuals `r_k − ‖p − s_k‖ − b` and the cost (their sum of squares) at `x`; when
/// `normal` is given, also accumulates `JᵀJ` and `Jᵀe` of the residuals' Jacobian.
fn evaluate<const D: usize>(
    samples: &[RangeSample],
    x: &SVector<f64, D>,
    normal: Option<(&mut SMatrix<f64, D, D>, &mut SVector<f64, D>)>,
) -> f64 {
    let p = Vector3::new(x[0], x[1], x[2]);
    let b = if D > 3 { x[3] } else { 0.0 };
    let mut cost = 0.0;
    let mut acc = normal;
    for s in samples {
        let d = p - Vector3::from(s.sensor_m);
        let dist = d.norm();
        let e = s.range_m - dist - b;
        cost += e * e;
        if let Some((jtj, jte)) = acc.as_mut() {
            // d e / d p = −(p − s)/‖p − s‖ (0 at the sensor itself), d e / d b = −1.
            let mut j = SVector::<f64, D>::zeros();
            if dist > 0.0 {
                for i in 0..3 {
                    j[i] = -d[i] / dist;
                }
            }
            if D > 3 {
                j[3] = -1.0;
            }
            **jtj += j * j.transpose();
            **jte += j * e;
        }
    }
    cost
}

fn levenberg_marquardt<const D: usize>(
    samples: &[RangeSample],
    mut x: SVector<f64, D>,
) -> Option<(f64, RangeFit)> {
    let mut mu = 1e-3;
    let mut cost = evaluate::<D>(samples, &x, None);
    for it in 1..=MAX_ITERATIONS {
        let mut jtj = SMatrix::<f64, D, D>::zeros();
        let mut jte = SVector::<f64, D>::zeros();
        evaluate::<D>(samples, &x, Some((&mut jtj, &mut jte)));
        // Gauss–Newton on e(x + δ) ≈ e + Jδ: (JᵀJ + μI) δ = −Jᵀe.
        let damped = jtj + SMatrix::<f64, D, D>::identity() * mu;
        let step = damped.cholesky()?.solve(&(-jte));
        let trial = x + step;
        let trial_cost = evaluate::<D>(samples, &trial, None);
        if trial_cost.is_finite() && trial_cost <= cost {
            x = trial;
            cost = trial_cost;
            mu = (mu * 0.3).max(1e-12);
            if step.norm() < STEP_TOLERANCE_M {
                return Some((cost, finish::<D>(samples, &x, cost, jtj, it)));
            }
        } else {
            mu *= 10.0;
            if mu > 1e12 {
                // No descent direction left at any damping: a minimum to working precision.
                return Some((cost, finish::<D>(samples, &x, cost, jtj, it)));
            }
        }
    }
    None
}

fn finish<const D: usize>(
    samples: &[RangeSample],
    x: &SVector<f64, D>,
    cost: f64,
    jtj: SMatrix<f64, D, D>,
    iterations: usize,
) -> RangeFit {
    // Dynamic-size for the eigenvalues only: nalgebra's symmetric eigen solver needs a
    // dimension it can reduce, which a generic `Const<D>` does not name.
    let eig = DMatrix::from_iterator(D, D, jtj.iter().copied()).symmetric_eigenvalues();
    let (lo, hi) = (eig.min(), eig.max());
    #[allow(clippy::cast_precision_loss)] // a count of at most a few million ranges
    let n = samples.len() as f64;
    RangeFit {
        position_m: [x[0], x[1], x[2]],
        bias_m: if D > 3 { x[3] } else { 0.0 },
        rms_residual_m: (cost / n).sqrt(),
        conditioning: if hi > 0.0 { lo.max(0.0) / hi } else { 0.0 },
        iterations,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ranges(sensors: &[[f64; 3]], target: [f64; 3], bias: f64) -> Vec<RangeSample> {
        sensors
            .iter()
            .map(|s| RangeSample {
                sensor_m: *s,
                range_m: (Vector3::from(*s) - Vector3::from(target)).norm() + bias,
            })
            .collect()
    }

    fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
        (Vector3::from(a) - Vector3::from(b)).norm()
    }

    const TETRA: [[f64; 3]; 4] = [
        [0.0, 0.0, 0.0],
        [2.0, 0.0, 0.0],
        [0.0, 2.0, 0.0],
        [0.0, 0.0, -2.0],
    ];

    #[test]
    fn exact_ranges_give_the_target() {
        let t = [0.7, 0.4, -0.5];
        let f = fit(&ranges(&TETRA, t, 0.0), BiasModel::None).unwrap();
        assert!(dist(f.position_m, t) < 1e-9, "{f:?}");
        assert!(f.rms_residual_m < 1e-9);
        assert!(f.bias_m == 0.0);
    }

    #[test]
    fn a_shared_bias_is_found_with_five_sensors_around_the_target() {
        let mut s = TETRA.to_vec();
        s.push([2.0, 2.0, -2.0]);
        let t = [0.7, 0.4, -0.5];
        let f = fit(&ranges(&s, t, 0.3), BiasModel::Shared).unwrap();
        assert!(dist(f.position_m, t) < 1e-8, "{f:?}");
        assert!((f.bias_m - 0.3).abs() < 1e-8, "{f:?}");
        assert!(f.conditioning > 1e-3, "{f:?}");
        // Without the bias in the model, the same ranges leave a residual and miss.
        let g = fit(&ranges(&s, t, 0.3), BiasModel::None).unwrap();
        assert!(
            g.rms_residual_m > 0.01 && dist(g.position_m, t) > 0.01,
            "{g:?}"
        );
    }

    #[test]
    fn the_planar_layout_determines_the_plane_and_the_bias_but_z_only_weakly() {
        // docs/localization.md's static test: four sensors on the floor, the target among them.
        let s = [
            [0.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [1.0, 0.0, 0.0],
            [1.0, 1.0, 0.0],
        ];
        let t = [0.3, 0.6, 0.0];
        let f = fit(&ranges(&s, t, 0.3), BiasModel::Shared).unwrap();
        assert!(dist(f.position_m, t) < 1e-6, "{f:?}");
        assert!((f.bias_m - 0.3).abs() < 1e-6);
        // z enters the ranges only to second order at z = 0: JᵀJ is singular there.
        assert!(f.conditioning < 1e-9, "{f:?}");
    }

    #[test]
    fn a_moving_sensor_counts_once_per_position() {
        // One sensor on a circle around the target, the target off its plane: ranges from
        // twelve positions fix the target and the bias.
        let t = [0.2, -0.1, 1.0];
        let s: Vec<[f64; 3]> = (0..12)
            .map(|k| {
                let a = f64::from(k) * std::f64::consts::PI / 6.0;
                [a.cos(), a.sin(), 0.3 * (2.0 * a).sin()]
            })
            .collect();
        let f = fit(&ranges(&s, t, -0.2), BiasModel::Shared).unwrap();
        assert!(dist(f.position_m, t) < 1e-7, "{f:?}");
        assert!((f.bias_m + 0.2).abs() < 1e-7);
    }

    #[test]
    fn the_mirror_start_picks_the_side_the_ranges_say() {
        // Sensors nearly coplanar (z within 1 cm of 0), the target 1 m below: a start in the
        // plane sees almost no gradient in z; the starts off the plane find the target.
        let s = [
            [0.0, 0.0, 0.0],
            [0.0, 1.0, 0.002],
            [1.0, 0.0, -0.004],
            [1.0, 1.0, 0.01],
            [0.5, 0.5, 0.0],
        ];
        let t = [0.3, 0.6, 1.0];
        let f = fit(&ranges(&s, t, 0.3), BiasModel::Shared).unwrap();
        assert!(dist(f.position_m, t) < 1e-5, "{f:?}");
        assert!((f.bias_m - 0.3).abs() < 1e-5, "{f:?}");
    }

    #[test]
    fn bad_input_is_an_error() {
        let s = ranges(&TETRA, [0.1, 0.2, 0.3], 0.0);
        assert_eq!(
            fit(&s[..3], BiasModel::Shared),
            Err(RangeFitError::TooFewRanges { got: 3, need: 4 })
        );
        let mut bad = s.clone();
        bad[2].range_m = f64::NAN;
        assert_eq!(
            fit(&bad, BiasModel::None),
            Err(RangeFitError::BadRange { index: 2 })
        );
        let mut bad = s;
        bad[1].sensor_m[0] = f64::INFINITY;
        assert_eq!(
            fit(&bad, BiasModel::None),
            Err(RangeFitError::BadRange { index: 1 })
        );
        bad[1].sensor_m[0] = 0.0;
        bad[0].range_m = -1.0;
        assert_eq!(
            fit(&bad, BiasModel::None),
            Err(RangeFitError::BadRange { index: 0 })
        );
    }
}
