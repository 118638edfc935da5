//! The two estimators every step uses: linear least squares over N samples (a `DMatrix`
//! design), and Levenberg–Marquardt for the nonlinear fits, with a fixed-size parameter vector
//! and an `N × P` Jacobian whose column count is known at compile time.

use nalgebra::{Const, DMatrix, DVector, Dyn, OMatrix, SMatrix, SVector};
use thiserror::Error;

/// The most iterations a nonlinear fit may take before it gives up.
pub const MAX_ITERATIONS: usize = 200;

/// Why a fit has no answer.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum FitError {
    #[error("{samples} samples cannot fit {parameters} parameters with a residual (need more samples than parameters)")]
    TooFewSamples { samples: usize, parameters: usize },
    #[error("the design matrix is rank deficient: the data cannot tell the parameters apart")]
    RankDeficient,
    #[error("the fit did not converge in {iterations} iterations")]
    NoConvergence { iterations: usize },
    #[error("the model cannot be evaluated at the starting guess")]
    BadStart,
}

/// A linear least-squares solution `x = (AᵀA)⁻¹Aᵀb` with its covariance `s²(AᵀA)⁻¹`.
#[derive(Debug, Clone, PartialEq)]
pub struct LinearFit {
    pub estimate: DVector<f64>,
    /// s²·(AᵀA)⁻¹, with s² = RSS / (N − P).
    pub covariance: DMatrix<f64>,
    pub residual_variance: f64,
    pub samples: usize,
}

impl LinearFit {
    /// The standard error of parameter `i`.
    pub fn standard_error(&self, i: usize) -> f64 {
        self.covariance
            .get((i, i))
            .map_or(f64::NAN, |v| v.max(0.0).sqrt())
    }
}

/// Solves `A·x ≈ b` in the least-squares sense. The normal matrix AᵀA is factored by Cholesky
/// (it is P × P with P ≤ 2 here, and well conditioned once its columns are scaled).
pub fn least_squares(a: &DMatrix<f64>, b: &DVector<f64>) -> Result<LinearFit, FitError> {
    let (n, p) = a.shape();
    if n <= p || b.len() != n {
        return Err(FitError::TooFewSamples {
            samples: n,
            parameters: p,
        });
    }
    // Scale each column to unit norm so that the Cholesky test for rank is unit-free.
    let scale = DVector::from_iterator(p, a.column_iter().map(|c| c.norm()));
    if scale.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
        return Err(FitError::RankDeficient);
    }
    let mut a_s = a.clone();
    for (mut col, s) in a_s.column_iter_mut().zip(scale.iter()) {
        col /= *s;
    }
    let normal = a_s.transpose() * &a_s;
    let chol = normal.clone().cholesky().ok_or(FitError::RankDeficient)?;
    let inv_s = chol.inverse();
    // A condition number past 1e12 leaves no digits in the estimate.
    let eig = normal.symmetric_eigenvalues();
    if eig.min() <= eig.max() * 1e-12 {
        return Err(FitError::RankDeficient);
    }
    let x_s = chol.solve(&(a_s.transpose() * b));
    let residual = b - &a_s * &x_s;
    let residual_variance = residual.norm_squared() / (n - p) as f64;
    let estimate = x_s.component_div(&scale);
    let mut covariance = inv_s * residual_variance;
    for i in 0..p {
        for j in 0..p {
            if let (Some(c), Some(si), Some(sj)) =
                (covariance.get_mut((i, j)), scale.get(i), scale.get(j))
            {
                *c /= si * sj;
            }
        }
    }
    Ok(LinearFit {
        estimate,
        covariance,
        residual_variance,
        samples: n,
    })
}

/// A nonlinear least-squares solution.
#[derive(Debug, Clone, PartialEq)]
pub struct NonlinearFit<const P: usize> {
    pub estimate: SVector<f64, P>,
    /// s²·(JᵀJ)⁻¹ at the solution, s² = RSS / (N − P). It assumes independent residuals.
    pub covariance: SMatrix<f64, P, P>,
    pub residual_variance: f64,
    pub iterations: usize,
}

impl<const P: usize> NonlinearFit<P> {
    pub fn standard_error(&self, i: usize) -> f64 {
        self.covariance
            .get((i, i))
            .map_or(f64::NAN, |v| v.max(0.0).sqrt())
    }
}

/// Levenberg–Marquardt with Marquardt's diagonal scaling and a forward-difference Jacobian.
///
/// `model(p, out)` writes the N residuals (data − model) for parameters `p` into `out` and
/// returns false where `p` is outside the model's domain (the step is then refused).
pub fn levenberg_marquardt<const P: usize>(
    n: usize,
    start: SVector<f64, P>,
    mut model: impl FnMut(&SVector<f64, P>, &mut [f64]) -> bool,
) -> Result<NonlinearFit<P>, FitError> {
    if n <= P {
        return Err(FitError::TooFewSamples {
            samples: n,
            parameters: P,
        });
    }
    let mut p = start;
    let mut r = vec![0.0; n];
    if !model(&p, &mut r) || r.iter().any(|v| !v.is_finite()) {
        return Err(FitError::BadStart);
    }
    let mut cost: f64 = r.iter().map(|v| v * v).sum();
    let mut lambda = 1e-3;
    let mut trial = vec![0.0; n];
    let mut jac: OMatrix<f64, Dyn, Const<P>> = OMatrix::zeros_generic(Dyn(n), Const::<P>);
    for iteration in 1..=MAX_ITERATIONS {
        jacobian(&p, &r, &mut model, &mut trial, &mut jac)?;
        let jtj: SMatrix<f64, P, P> = jac.transpose() * &jac;
        let jtr: SVector<f64, P> = jac.transpose() * DVector::from_column_slice(&r);
        let mut improved = false;
        while lambda < 1e16 {
            let mut a = jtj;
            for i in 0..P {
                if let Some(d) = a.get_mut((i, i)) {
                    *d += lambda * jtj[(i, i)].max(1e-300);
                }
            }
            let Some(chol) = a.cholesky() else {
                lambda *= 10.0;
                continue;
            };
            // r = data − model, J = ∂r/∂p, so the step that lowers |r|² is −(JᵀJ)⁻¹Jᵀr.
            let step = -chol.solve(&jtr);
            let next = p + step;
            if model(&next, &mut trial) && trial.iter().all(|v| v.is_finite()) {
                let c: f64 = trial.iter().map(|v| v * v).sum();
                if c < cost {
                    let small = step
                        .iter()
                        .zip(next.iter())
                        .all(|(s, x)| s.abs() <= 1e-10 * x.abs().max(1e-30));
                    let flat = cost - c <= 1e-14 * cost;
                    p = next;
                    cost = c;
                    std::mem::swap(&mut r, &mut trial);
                    lambda = (lambda * 0.3).max(1e-12);
                    improved = true;
                    if small || flat {
                        return finish(n, p, cost, iteration, &mut model, &r, &mut trial, &mut jac);
                    }
                    break;
                }
            }
            lambda *= 10.0;
        }
        if !improved {
            // No step lowers the cost: a minimum to within rounding.
            return finish(n, p, cost, iteration, &mut model, &r, &mut trial, &mut jac);
        }
    }
    Err(FitError::NoConvergence {
        iterations: MAX_ITERATIONS,
    })
}

fn jacobian<const P: usize>(
    p: &SVector<f64, P>,
    r: &[f64],
    model: &mut impl FnMut(&SVector<f64, P>, &mut [f64]) -> bool,
    trial: &mut [f64],
    jac: &mut OMatrix<f64, Dyn, Const<P>>,
) -> Result<(), FitError> {
    for j in 0..P {
        let h = 1e-7 * p[j].abs().max(1e-9);
        let mut q = *p;
        q[j] += h;
        let mut ok = model(&q, trial);
        let mut hh = h;
        if !ok {
            q[j] = p[j] - h;
            hh = -h;
            ok = model(&q, trial);
        }
        if !ok {
            return Err(FitError::RankDeficient);
        }
        for (i, (t, r0)) in trial.iter().zip(r).enumerate() {
            jac[(i, j)] = (t - r0) / hh;
        }
    }
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn finish<const P: usize>(
    n: usize,
    p: SVector<f64, P>,
    cost: f64,
    iterations: usize,
    model: &mut impl FnMut(&SVector<f64, P>, &mut [f64]) -> bool,
    r: &[f64],
    trial: &mut [f64],
    jac: &mut OMatrix<f64, Dyn, Const<P>>,
) -> Result<NonlinearFit<P>, FitError> {
    jacobian(&p, r, model, trial, jac)?;
    let jtj: SMatrix<f64, P, P> = jac.transpose() * &*jac;
    // Invert with the diagonal scaled out, as in `least_squares`.
    let d = SVector::<f64, P>::from_iterator((0..P).map(|i| jtj[(i, i)].max(1e-300).sqrt()));
    let scaled = SMatrix::<f64, P, P>::from_fn(|i, j| jtj[(i, j)] / (d[i] * d[j]));
    let inv = scaled.cholesky().ok_or(FitError::RankDeficient)?.inverse();
    let residual_variance = cost / (n - P) as f64;
    let covariance =
        SMatrix::<f64, P, P>::from_fn(|i, j| inv[(i, j)] / (d[i] * d[j]) * residual_variance);
    Ok(NonlinearFit {
        estimate: p,
        covariance,
        residual_variance,
        iterations,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_line_through_exact_points_has_zero_error() {
        let a = DMatrix::from_row_slice(3, 2, &[1.0, 1.0, 2.0, 1.0, 3.0, 1.0]);
        let b = DVector::from_vec(vec![3.0, 5.0, 7.0]);
        let f = least_squares(&a, &b).unwrap();
        assert!((f.estimate[0] - 2.0).abs() < 1e-12 && (f.estimate[1] - 1.0).abs() < 1e-12);
        assert!(f.standard_error(0) < 1e-6);
    }

    #[test]
    fn standard_errors_match_the_textbook_slope_formula() {
        // y = 2x + noise with known residuals: se(slope) = s / sqrt(Σx²) for a line through 0.
        let x = [1.0, 2.0, 3.0, 4.0, 5.0];
        let e = [0.1, -0.2, 0.15, -0.05, 0.0];
        let a = DMatrix::from_column_slice(5, 1, &x);
        let b = DVector::from_iterator(5, x.iter().zip(e).map(|(x, e)| 2.0 * x + e));
        let f = least_squares(&a, &b).unwrap();
        let sxx: f64 = x.iter().map(|v| v * v).sum();
        let k = x.iter().zip(b.iter()).map(|(x, y)| x * y).sum::<f64>() / sxx;
        let rss: f64 = x
            .iter()
            .zip(b.iter())
            .map(|(x, y)| (y - k * x).powi(2))
            .sum();
        assert!((f.estimate[0] - k).abs() < 1e-12);
        assert!((f.standard_error(0) - (rss / 4.0 / sxx).sqrt()).abs() < 1e-12);
    }

    #[test]
    fn degenerate_designs_are_refused() {
        let a = DMatrix::from_row_slice(3, 2, &[1.0, 2.0, 2.0, 4.0, 3.0, 6.0]);
        let b = DVector::from_vec(vec![1.0, 2.0, 3.0]);
        assert_eq!(least_squares(&a, &b), Err(FitError::RankDeficient));
        let a = DMatrix::from_row_slice(2, 2, &[1.0, 0.0, 0.0, 1.0]);
        let b = DVector::from_vec(vec![1.0, 2.0]);
        assert!(matches!(
            least_squares(&a, &b),
            Err(FitError::TooFewSamples { .. })
        ));
    }

    #[test]
    fn marquardt_fits_an_exponential() {
        let t: Vec<f64> = (0..50).map(|i| f64::from(i) * 0.1).collect();
        let y: Vec<f64> = t.iter().map(|t| 3.0 * (-t / 0.7).exp()).collect();
        let f = levenberg_marquardt(t.len(), SVector::<f64, 2>::new(1.0, 2.0), |p, out| {
            if p[1] <= 0.0 {
                return false;
            }
            for ((o, t), y) in out.iter_mut().zip(&t).zip(&y) {
                *o = y - p[0] * (-t / p[1]).exp();
            }
            true
        })
        .unwrap();
        assert!((f.estimate[0] - 3.0).abs() < 1e-6, "{:?}", f.estimate);
        assert!((f.estimate[1] - 0.7).abs() < 1e-6, "{:?}", f.estimate);
    }
}
