//! The continuous algebraic Riccati equation `AᵀX + XA − XBR⁻¹BᵀX + Q = 0` and its stabilising
//! solution, the LQR's gain `K = R⁻¹BᵀX`.
//!
//! Method:
//! 1. Stabilisability and detectability at λ = 0 (the hover model's only open-loop eigenvalue)
//!    by the PBH rank test: `[A  B]` and `[A; Q]` must have full rank n. A failure names the
//!    state (its index) with the largest share of the offending mode.
//! 2. The matrix sign function of the Hamiltonian `H = [A, −G; −Q, −Aᵀ]`, `G = BR⁻¹Bᵀ`, by
//!    Newton's iteration `Z ← ½(cZ + (cZ)⁻¹)` with determinant scaling `c = |det Z|^(−1/2n)`
//!    (off once the iteration is close), at most [`MAX_SIGN_ITERATIONS`]. The stable invariant
//!    subspace `[I; X]` is the null space of `sign(H) + I`, which gives X by least squares.
//!    A Hamiltonian with eigenvalues on the imaginary axis (no stabilising solution) has no
//!    sign: the iteration does not converge, and that is an error.
//! 3. Newton–Kleinman refinement in its correction form: with `A_c = A − GX` stable, solve the
//!    Lyapunov equation `A_cᵀΔ + ΔA_c = −Res(X)` and set `X ← X + Δ`. Kleinman (1968): from a
//!    stabilising start every iterate is stabilising and the iteration converges quadratically
//!    to the stabilising solution; each step's A_c is checked stable before it is used, the
//!    step stops once Δ is at rounding level or the residual stops falling, at most
//!    [`MAX_NEWTON_ITERATIONS`] steps.
//! 4. The answer is accepted only if the closed loop `A − BK` has every eigenvalue in the open
//!    left half-plane and the relative residual is below [`RESIDUAL_TOLERANCE`].
//!
//! The Lyapunov equation is solved through its Kronecker form, an n² × n² LU (n = 16 for the
//! default design: 256 × 256); the sizes are run-time ones (12 states plus the integrators
//! chosen), hence `DMatrix`.

use nalgebra::DMatrix;
use thiserror::Error;

/// Most sign-function iterations (it converges in 10–30 on well-posed problems).
pub const MAX_SIGN_ITERATIONS: usize = 100;
/// Most Newton–Kleinman refinement steps after the sign function.
pub const MAX_NEWTON_ITERATIONS: usize = 20;
/// The largest relative residual `‖Res(X)‖ / (‖AᵀX‖ + ‖XA‖ + ‖XGX‖ + ‖Q‖)` accepted.
pub const RESIDUAL_TOLERANCE: f64 = 1e-10;
/// Relative size below which a singular value counts as zero in the PBH tests.
const RANK_TOLERANCE: f64 = 1e-9;
/// The largest state dimension accepted (12 states + 12 integrators).
pub const MAX_STATES: usize = 24;

/// Why there is no stabilising solution (or it could not be found).
#[derive(Debug, Clone, PartialEq, Error)]
pub enum CareError {
    #[error("matrix sizes do not agree: A {a:?}, B {b:?}, Q {q:?}, R {r:?}")]
    Shape {
        a: (usize, usize),
        b: (usize, usize),
        q: (usize, usize),
        r: (usize, usize),
    },
    #[error("{0} has a value that is not finite")]
    NotFinite(&'static str),
    #[error("{0} is not symmetric")]
    NotSymmetric(&'static str),
    #[error("R is not positive definite")]
    RNotPositiveDefinite,
    #[error("Q is not positive semidefinite (smallest eigenvalue {0:e})")]
    QNotPositiveSemidefinite(f64),
    #[error("state {index} is part of a mode at λ = 0 that no input reaches (not stabilisable)")]
    Uncontrollable { index: usize },
    #[error("state {index} is part of a mode at λ = 0 that Q does not weigh (not detectable)")]
    Undetectable { index: usize },
    #[error("the Hamiltonian's sign iteration did not converge in {0} iterations (eigenvalues on or near the imaginary axis: no stabilising solution)")]
    SignNoConvergence(usize),
    #[error("a matrix to invert was singular ({0})")]
    Singular(&'static str),
    #[error("the solution does not stabilise: closed-loop eigenvalue with real part {0:e}")]
    NotStabilising(f64),
    #[error("the Riccati residual {0:e} is above the tolerance {RESIDUAL_TOLERANCE:e}")]
    Residual(f64),
}

/// The stabilising solution and how it was found.
#[derive(Debug, Clone, PartialEq)]
pub struct CareSolution {
    /// X, symmetric positive semidefinite.
    pub x: DMatrix<f64>,
    /// K = R⁻¹BᵀX (m × n); the control is u = −Kx.
    pub k: DMatrix<f64>,
    /// Eigenvalues of A − BK, (real, imaginary), sorted by real part, slowest last.
    pub closed_loop_eigenvalues: Vec<(f64, f64)>,
    /// The relative residual of the returned X (see [`RESIDUAL_TOLERANCE`]).
    pub residual: f64,
    pub sign_iterations: usize,
    pub newton_iterations: usize,
}

/// `AᵀX + XA − XGX + Q`.
pub fn residual(a: &DMatrix<f64>, g: &DMatrix<f64>, q: &DMatrix<f64>, x: &DMatrix<f64>) -> f64 {
    let atx = a.transpose() * x;
    let xa = x * a;
    let xgx = x * g * x;
    let res = &atx + &xa - &xgx + q;
    let scale = atx.norm() + xa.norm() + xgx.norm() + q.norm();
    if scale > 0.0 {
        res.norm() / scale
    } else {
        res.norm()
    }
}

fn check_inputs(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
) -> Result<(), CareError> {
    let n = a.nrows();
    let m = b.ncols();
    if n == 0
        || n > MAX_STATES
        || a.ncols() != n
        || b.nrows() != n
        || m == 0
        || q.shape() != (n, n)
        || r.shape() != (m, m)
    {
        return Err(CareError::Shape {
            a: a.shape(),
            b: b.shape(),
            q: q.shape(),
            r: r.shape(),
        });
    }
    for (name, mat) in [("A", a), ("B", b), ("Q", q), ("R", r)] {
        if mat.iter().any(|v| !v.is_finite()) {
            return Err(CareError::NotFinite(name));
        }
    }
    for (name, mat) in [("Q", q), ("R", r)] {
        let scale = mat.amax().max(f64::MIN_POSITIVE);
        if (mat - mat.transpose()).amax() > 1e-12 * scale {
            return Err(CareError::NotSymmetric(name));
        }
    }
    if r.clone().cholesky().is_none() {
        return Err(CareError::RNotPositiveDefinite);
    }
    let eq = q.clone().symmetric_eigenvalues();
    let qmin = eq.min();
    if qmin < -1e-12 * eq.amax().max(f64::MIN_POSITIVE) {
        return Err(CareError::QNotPositiveSemidefinite(qmin));
    }
    Ok(())
}

/// The index of the largest component of each near-null singular vector, if any.
fn null_direction(
    singular_values: &nalgebra::DVector<f64>,
    vectors: &DMatrix<f64>,
    by_column: bool,
) -> Option<usize> {
    let smax = singular_values.amax();
    let (i, _) = singular_values
        .iter()
        .enumerate()
        .filter(|(_, s)| **s <= RANK_TOLERANCE * smax)
        .min_by(|a, b| a.1.total_cmp(b.1))?;
    let v: Vec<f64> = if by_column {
        vectors.column(i).iter().copied().collect()
    } else {
        vectors.row(i).iter().copied().collect()
    };
    v.iter()
        .enumerate()
        .max_by(|a, b| a.1.abs().total_cmp(&b.1.abs()))
        .map(|(j, _)| j)
}

/// The PBH tests at λ = 0, on B scaled by R^(−1/2) and on Q, so that the rank tolerance does not
/// depend on the input and state units.
fn pbh_at_zero(
    a: &DMatrix<f64>,
    b_scaled: &DMatrix<f64>,
    q: &DMatrix<f64>,
) -> Result<(), CareError> {
    let n = a.nrows();
    let m = b_scaled.ncols();
    // Controllability: wᵀ[A B] = 0 for a left null vector w (a column of U).
    let mut ab = DMatrix::zeros(n, n + m);
    ab.view_mut((0, 0), (n, n)).copy_from(a);
    ab.view_mut((0, n), (n, m)).copy_from(b_scaled);
    let svd = ab.svd(true, false);
    if let Some(u) = &svd.u {
        if let Some(index) = null_direction(&svd.singular_values, u, true) {
            return Err(CareError::Uncontrollable { index });
        }
    }
    // Detectability: [A; Q]v = 0 for a right null vector v (a row of Vᵀ).
    let mut aq = DMatrix::zeros(2 * n, n);
    aq.view_mut((0, 0), (n, n)).copy_from(a);
    aq.view_mut((n, 0), (n, n)).copy_from(q);
    let svd = aq.svd(false, true);
    if let Some(vt) = &svd.v_t {
        if let Some(index) = null_direction(&svd.singular_values, vt, false) {
            return Err(CareError::Undetectable { index });
        }
    }
    Ok(())
}

/// Eigenvalues (real, imaginary) of a square matrix, sorted by real part (most negative first).
pub fn eigenvalues(m: &DMatrix<f64>) -> Vec<(f64, f64)> {
    let mut e: Vec<(f64, f64)> = m
        .clone()
        .complex_eigenvalues()
        .iter()
        .map(|c| (c.re, c.im))
        .collect();
    e.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.total_cmp(&b.1)));
    e
}

fn max_real(m: &DMatrix<f64>) -> f64 {
    eigenvalues(m)
        .iter()
        .map(|e| e.0)
        .fold(f64::NEG_INFINITY, f64::max)
}

/// The sign of the Hamiltonian, by the scaled Newton iteration.
fn sign(h: DMatrix<f64>) -> Result<(DMatrix<f64>, usize), CareError> {
    let dim = h.nrows() as f64;
    let mut z = h;
    let mut scaling = true;
    for it in 1..=MAX_SIGN_ITERATIONS {
        let lu = z.clone().lu();
        let log_det: f64 = lu.u().diagonal().iter().map(|d| d.abs().ln()).sum();
        let inv = lu
            .try_inverse()
            .ok_or(CareError::Singular("sign iterate"))?;
        let c = if scaling { (-log_det / dim).exp() } else { 1.0 };
        if !c.is_finite() {
            return Err(CareError::Singular("sign iterate"));
        }
        let next = (&z * c + inv / c) * 0.5;
        let change = (&next - &z).norm() / next.norm();
        z = next;
        if !change.is_finite() {
            return Err(CareError::SignNoConvergence(it));
        }
        if change < 1e-2 {
            // Close: unscaled steps converge quadratically and scaling would only disturb them.
            scaling = false;
        }
        if change < 1e-13 {
            return Ok((z, it));
        }
    }
    Err(CareError::SignNoConvergence(MAX_SIGN_ITERATIONS))
}

/// X from the stable invariant subspace: `[W₁₂; W₂₂ + I]X = −[W₁₁ + I; W₂₁]`.
fn from_sign(w: &DMatrix<f64>, n: usize) -> Result<DMatrix<f64>, CareError> {
    let eye = DMatrix::<f64>::identity(n, n);
    let mut lhs = DMatrix::zeros(2 * n, n);
    let mut rhs = DMatrix::zeros(2 * n, n);
    lhs.view_mut((0, 0), (n, n))
        .copy_from(&w.view((0, n), (n, n)));
    lhs.view_mut((n, 0), (n, n))
        .copy_from(&(w.view((n, n), (n, n)) + &eye));
    rhs.view_mut((0, 0), (n, n))
        .copy_from(&(-(w.view((0, 0), (n, n)) + &eye)));
    rhs.view_mut((n, 0), (n, n))
        .copy_from(&(-w.view((n, 0), (n, n))));
    let x = lhs
        .svd(true, true)
        .solve(&rhs, 1e-14)
        .map_err(|_| CareError::Singular("stable subspace"))?;
    Ok((&x + x.transpose()) * 0.5)
}

/// Solves `A_cᵀΔ + ΔA_c = −E` through the Kronecker form (column-major vec).
fn lyapunov(ac: &DMatrix<f64>, e: &DMatrix<f64>) -> Result<DMatrix<f64>, CareError> {
    let n = ac.nrows();
    let eye = DMatrix::<f64>::identity(n, n);
    let act = ac.transpose();
    let l = eye.kronecker(&act) + act.kronecker(&eye);
    let rhs = nalgebra::DVector::from_iterator(n * n, e.iter().map(|v| -v));
    let d = l
        .lu()
        .solve(&rhs)
        .ok_or(CareError::Singular("Lyapunov operator"))?;
    let d = DMatrix::from_column_slice(n, n, d.as_slice());
    Ok((&d + d.transpose()) * 0.5)
}

/// The stabilising solution of the CARE for (A, B, Q, R).
pub fn solve(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
) -> Result<CareSolution, CareError> {
    check_inputs(a, b, q, r)?;
    let n = a.nrows();
    let r_inv = r
        .clone()
        .cholesky()
        .ok_or(CareError::RNotPositiveDefinite)?
        .inverse();
    let r_inv = (&r_inv + r_inv.transpose()) * 0.5;
    // B·R^(−1/2) through R⁻¹'s Cholesky factor L (R⁻¹ = LLᵀ), for the rank test.
    let b_scaled = b * r_inv
        .clone()
        .cholesky()
        .ok_or(CareError::RNotPositiveDefinite)?
        .l();
    pbh_at_zero(a, &b_scaled, q)?;
    let g = b * &r_inv * b.transpose();
    let g = (&g + g.transpose()) * 0.5;

    let mut h = DMatrix::zeros(2 * n, 2 * n);
    h.view_mut((0, 0), (n, n)).copy_from(a);
    h.view_mut((0, n), (n, n)).copy_from(&(-&g));
    h.view_mut((n, 0), (n, n)).copy_from(&(-q));
    h.view_mut((n, n), (n, n)).copy_from(&(-a.transpose()));
    let (w, sign_iterations) = sign(h)?;
    let mut x = from_sign(&w, n)?;

    let res_matrix = |x: &DMatrix<f64>| a.transpose() * x + x * a - x * &g * x + q;
    let mut res = residual(a, &g, q, &x);
    let mut newton_iterations = 0;
    for _ in 0..MAX_NEWTON_ITERATIONS {
        let ac = a - &g * &x;
        let worst = max_real(&ac);
        if worst.is_nan() || worst >= 0.0 {
            return Err(CareError::NotStabilising(worst));
        }
        let delta = lyapunov(&ac, &res_matrix(&x))?;
        let candidate = &x + &delta;
        let res_next = residual(a, &g, q, &candidate);
        if !res_next.is_finite() || res_next >= res {
            // At rounding level: a further step only moves X within its own noise.
            break;
        }
        newton_iterations += 1;
        let small = delta.norm() <= 1e-15 * candidate.norm() * n as f64;
        x = candidate;
        res = res_next;
        if small {
            break;
        }
    }
    let k = &r_inv * b.transpose() * &x;
    let closed = a - b * &k;
    let closed_loop_eigenvalues = eigenvalues(&closed);
    let worst = closed_loop_eigenvalues
        .iter()
        .map(|e| e.0)
        .fold(f64::NEG_INFINITY, f64::max);
    if worst.is_nan() || worst >= 0.0 {
        return Err(CareError::NotStabilising(worst));
    }
    if res.is_nan() || res > RESIDUAL_TOLERANCE {
        return Err(CareError::Residual(res));
    }
    Ok(CareSolution {
        x,
        k,
        closed_loop_eigenvalues,
        residual: res,
        sign_iterations,
        newton_iterations,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn m(rows: usize, cols: usize, v: &[f64]) -> DMatrix<f64> {
        DMatrix::from_row_slice(rows, cols, v)
    }

    #[test]
    fn double_integrator_has_the_closed_form_solution() {
        // ẍ = u, Q = diag(1, 0), R = 1: K = [1, √2], X = [[√2, 1], [1, √2]].
        let a = m(2, 2, &[0.0, 1.0, 0.0, 0.0]);
        let b = m(2, 1, &[0.0, 1.0]);
        let q = m(2, 2, &[1.0, 0.0, 0.0, 0.0]);
        let r = m(1, 1, &[1.0]);
        let s = solve(&a, &b, &q, &r).unwrap();
        let r2 = 2f64.sqrt();
        assert!((s.k[(0, 0)] - 1.0).abs() < 1e-14, "{}", s.k);
        assert!((s.k[(0, 1)] - r2).abs() < 1e-14, "{}", s.k);
        assert!((s.x[(0, 0)] - r2).abs() < 1e-14);
        assert!((s.x[(0, 1)] - 1.0).abs() < 1e-14);
        assert!(s.residual < 1e-15, "{}", s.residual);
        // Poles of s² + √2 s + 1.
        for (re, im) in &s.closed_loop_eigenvalues {
            assert!((re + r2 / 2.0).abs() < 1e-12 && (im.abs() - r2 / 2.0).abs() < 1e-12);
        }
    }

    #[test]
    fn scalar_unstable_plant() {
        // ẋ = a x + b u: X = (a + √(a² + b²q/r)) r / b².
        let (a, b, q, r) = (2.0, 3.0, 5.0, 7.0);
        let s = solve(
            &m(1, 1, &[a]),
            &m(1, 1, &[b]),
            &m(1, 1, &[q]),
            &m(1, 1, &[r]),
        )
        .unwrap();
        let x = (a + (a * a + b * b * q / r).sqrt()) * r / (b * b);
        assert!((s.x[(0, 0)] - x).abs() < 1e-13 * x, "{} vs {x}", s.x);
    }

    #[test]
    fn an_unreachable_integrator_is_named() {
        // x₀ integrates u, x₁ integrates x₀, x₂ integrates nothing but is weighted: λ = 0
        // uncontrollable, named as state 2.
        let a = m(3, 3, &[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        let b = m(3, 1, &[1.0, 0.0, 0.0]);
        let q = DMatrix::identity(3, 3);
        let r = m(1, 1, &[1.0]);
        assert_eq!(
            solve(&a, &b, &q, &r).unwrap_err(),
            CareError::Uncontrollable { index: 2 }
        );
    }

    #[test]
    fn an_unweighted_integrator_is_named() {
        // ẋ₀ = u, ẋ₁ = x₀, only x₀ weighted: x₁'s mode at 0 is invisible to Q.
        let a = m(2, 2, &[0.0, 0.0, 1.0, 0.0]);
        let b = m(2, 1, &[1.0, 0.0]);
        let q = m(2, 2, &[1.0, 0.0, 0.0, 0.0]);
        let r = m(1, 1, &[1.0]);
        assert_eq!(
            solve(&a, &b, &q, &r).unwrap_err(),
            CareError::Undetectable { index: 1 }
        );
    }

    #[test]
    fn bad_matrices_are_typed_errors() {
        let a = m(1, 1, &[0.0]);
        let b = m(1, 1, &[1.0]);
        let one = m(1, 1, &[1.0]);
        assert_eq!(
            solve(&a, &b, &one, &m(1, 1, &[0.0])).unwrap_err(),
            CareError::RNotPositiveDefinite
        );
        assert!(matches!(
            solve(&a, &b, &m(1, 1, &[-1.0]), &one).unwrap_err(),
            CareError::QNotPositiveSemidefinite(_)
        ));
        assert_eq!(
            solve(&m(1, 1, &[f64::NAN]), &b, &one, &one).unwrap_err(),
            CareError::NotFinite("A")
        );
        assert!(matches!(
            solve(&a, &m(2, 1, &[1.0, 1.0]), &one, &one).unwrap_err(),
            CareError::Shape { .. }
        ));
        let q = m(2, 2, &[1.0, 0.5, 0.0, 1.0]);
        assert_eq!(
            solve(&DMatrix::zeros(2, 2), &m(2, 1, &[1.0, 1.0]), &q, &one).unwrap_err(),
            CareError::NotSymmetric("Q")
        );
    }

    #[test]
    fn a_mode_on_the_imaginary_axis_has_no_stabilising_solution() {
        // An undamped oscillator no input reaches, weighted by Q: λ = ±i, not at 0, so the PBH
        // test at 0 passes and the sign iteration must refuse it.
        let a = m(3, 3, &[0.0, 1.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, -1.0]);
        let b = m(3, 1, &[0.0, 0.0, 1.0]);
        let q = DMatrix::identity(3, 3);
        let r = m(1, 1, &[1.0]);
        let e = solve(&a, &b, &q, &r).unwrap_err();
        assert!(
            matches!(
                e,
                CareError::SignNoConvergence(_)
                    | CareError::Singular(_)
                    | CareError::NotStabilising(_)
                    | CareError::Residual(_)
            ),
            "{e:?}"
        );
    }
}
