//! Continuous algebraic Riccati equation (CARE) solver: `A'P + PA - P B R^-1 B' P + Q = 0`.
//!
//! Used by the LQR designs (seed 000, eq. (29)). Design-time code: it allocates freely and is
//! never called inside the control cycle.
//!
//! # Method
//!
//! 1. The stabilising solution spans the stable invariant subspace of the Hamiltonian
//!    `H = [A, -G; -Q, -A']` with `G = B R^-1 B'`. We compute `W = sign(H)` by the Newton
//!    iteration `Z <- (c Z + (c Z)^-1) / 2` with determinant scaling `c = |det Z|^(-1/2n)`
//!    (Byers 1987), then solve the over-determined system `[W12; W22 + I] P = -[W11 + I; W21]`
//!    in the least-squares sense (Gardiner & Laub 1986).
//! 2. The sign-function estimate is refined by Newton steps on the Riccati residual
//!    (Kleinman's iteration written as a correction): with `Ac = A - G P`, solve the Lyapunov
//!    equation `Ac' D + D Ac = -Res(P)` and set `P <- P + D`. Lyapunov equations are solved
//!    through their Kronecker form, which is exact and adequate for the small (`n <= 16`)
//!    systems of this project.
//! 3. The result is accepted only if `A - B K` is Hurwitz and the normalised residual is small.
//!
//! The sign function alone loses digits on badly scaled plants (the gantry of seed 000 has
//! entries from 0.06 to 1.7e4 in `A` and 1.9e6 in `G`); the Newton steps restore them.
//!
//! ```
//! use controllers::care::solve_care_fixed;
//! use nalgebra::{Matrix1, Matrix2, Matrix2x1};
//! // Double integrator, Q = I, R = 1: P = [[sqrt 3, 1], [1, sqrt 3]], K = [1, sqrt 3].
//! let a = Matrix2::new(0.0, 1.0, 0.0, 0.0);
//! let b = Matrix2x1::new(0.0, 1.0);
//! let (p, k) = solve_care_fixed(&a, &b, &Matrix2::identity(), &Matrix1::new(1.0)).unwrap();
//! assert!((p[(0, 0)] - 3f64.sqrt()).abs() < 1e-9);
//! assert!((k[(0, 1)] - 3f64.sqrt()).abs() < 1e-9);
//! ```

use nalgebra::{DMatrix, DVector, SMatrix, Schur, LU, SVD};

/// Why the CARE could not be solved.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CareError {
    /// A matrix has the wrong shape for the others.
    #[error("matrix {name} is {rows}x{cols}, expected {expected_rows}x{expected_cols}")]
    DimensionMismatch {
        /// Which argument (`a`, `b`, `q`, `r`).
        name: &'static str,
        /// Rows given.
        rows: usize,
        /// Columns given.
        cols: usize,
        /// Rows expected.
        expected_rows: usize,
        /// Columns expected.
        expected_cols: usize,
    },
    /// An input contains NaN or infinity, or the computation produced one.
    #[error("non-finite value in {name}")]
    NonFinite {
        /// Which matrix (an argument name, or `P` for the result).
        name: &'static str,
    },
    /// `R` is not symmetric positive definite, so `R^-1` does not define a valid cost.
    #[error("R is not symmetric positive definite")]
    RNotPositiveDefinite,
    /// `Q` is not symmetric positive semi-definite.
    #[error("Q is not symmetric positive semi-definite")]
    QNotPositiveSemidefinite,
    /// No stabilising solution exists: the Hamiltonian has eigenvalues on (or numerically
    /// next to) the imaginary axis, i.e. (A, B) is not stabilisable or (Q, A) has an
    /// unobservable mode on the imaginary axis, or the solution found does not stabilise.
    #[error(
        "(A, B) not stabilisable or (Q, A) not detectable: no stabilising solution ({detail})"
    )]
    NotStabilisable {
        /// What was detected.
        detail: &'static str,
    },
    /// An iteration did not reach its tolerance.
    #[error("{stage} did not converge in {iterations} iterations (last relative change/residual {last:.3e})")]
    NotConverged {
        /// Which iteration (`sign function`, `newton refinement`).
        stage: &'static str,
        /// Iterations run.
        iterations: usize,
        /// Last relative change or normalised residual.
        last: f64,
    },
}

/// Tolerances and iteration limits for [`solve_care_with`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CareOptions {
    /// Most sign-function iterations.
    pub max_sign_iterations: usize,
    /// Relative change in the 1-norm at which the sign iteration stops.
    pub sign_tolerance: f64,
    /// Most Newton refinement steps.
    pub max_newton_steps: usize,
    /// Normalised residual (see [`CareSolution::relative_residual`]) at which refinement stops.
    pub residual_tolerance: f64,
    /// Largest normalised residual accepted as a solution.
    pub accept_residual: f64,
}

impl Default for CareOptions {
    fn default() -> Self {
        Self {
            max_sign_iterations: 100,
            sign_tolerance: 1e-13,
            max_newton_steps: 20,
            residual_tolerance: 1e-14,
            accept_residual: 1e-8,
        }
    }
}

/// The stabilising solution of the CARE with diagnostics.
#[derive(Debug, Clone, PartialEq)]
pub struct CareSolution {
    /// Symmetric positive semi-definite solution `P` (n x n).
    pub p: DMatrix<f64>,
    /// Optimal gain `K = R^-1 B' P` (m x n); `u = -K x`.
    pub k: DMatrix<f64>,
    /// `||Res||_F / (||Q||_F + 2 ||A'P||_F + ||P G P||_F)`: the residual relative to the size
    /// of the terms that cancel in it.
    pub relative_residual: f64,
    /// Sign-function iterations used.
    pub sign_iterations: usize,
    /// Newton refinement steps used.
    pub newton_steps: usize,
    /// Largest real part of the closed-loop eigenvalues of `A - B K` (negative).
    pub closed_loop_max_real: f64,
}

/// Solves the CARE with fixed-size nalgebra matrices; returns `(P, K)`.
pub fn solve_care_fixed<const N: usize, const M: usize>(
    a: &SMatrix<f64, N, N>,
    b: &SMatrix<f64, N, M>,
    q: &SMatrix<f64, N, N>,
    r: &SMatrix<f64, M, M>,
) -> Result<(SMatrix<f64, N, N>, SMatrix<f64, M, N>), CareError> {
    let sol = solve_care(
        &DMatrix::from_column_slice(N, N, a.as_slice()),
        &DMatrix::from_column_slice(N, M, b.as_slice()),
        &DMatrix::from_column_slice(N, N, q.as_slice()),
        &DMatrix::from_column_slice(M, M, r.as_slice()),
    )?;
    Ok((
        SMatrix::from_column_slice(sol.p.as_slice()),
        SMatrix::from_column_slice(sol.k.as_slice()),
    ))
}

/// Solves the CARE with default [`CareOptions`].
pub fn solve_care(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
) -> Result<CareSolution, CareError> {
    solve_care_with(a, b, q, r, &CareOptions::default())
}

/// Solves the CARE `A'P + PA - P B R^-1 B' P + Q = 0` for its stabilising solution.
pub fn solve_care_with(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
    options: &CareOptions,
) -> Result<CareSolution, CareError> {
    let n = a.nrows();
    let m = b.ncols();
    check_shape("a", a, n, n)?;
    check_shape("b", b, n, m)?;
    check_shape("q", q, n, n)?;
    check_shape("r", r, m, m)?;
    for (name, mat) in [("a", a), ("b", b), ("q", q), ("r", r)] {
        if !all_finite(mat) {
            return Err(CareError::NonFinite { name });
        }
    }
    if n == 0 || m == 0 {
        return Err(CareError::DimensionMismatch {
            name: "a",
            rows: n,
            cols: m,
            expected_rows: 1,
            expected_cols: 1,
        });
    }
    check_r(r)?;
    check_q(q)?;

    // G = B R^-1 B'. R was checked positive definite, so Cholesky succeeds.
    let r_inv = r
        .clone()
        .cholesky()
        .ok_or(CareError::RNotPositiveDefinite)?
        .inverse();
    let g = symmetrise(&(b * &r_inv * b.transpose()));

    let (p0, sign_iterations) = sign_function_solution(a, &g, q, options)?;
    let (p, newton_steps, relative_residual) = newton_refine(a, &g, q, p0, options)?;
    if !all_finite(&p) {
        return Err(CareError::NonFinite { name: "P" });
    }
    if relative_residual > options.accept_residual {
        return Err(CareError::NotConverged {
            stage: "newton refinement",
            iterations: newton_steps,
            last: relative_residual,
        });
    }
    let k = &r_inv * b.transpose() * &p;
    let closed_loop = a - b * &k;
    let closed_loop_max_real =
        max_real_eigenvalue(&closed_loop).ok_or(CareError::NotConverged {
            stage: "closed-loop eigenvalues",
            iterations: 0,
            last: f64::NAN,
        })?;
    if closed_loop_max_real >= 0.0 {
        return Err(CareError::NotStabilisable {
            detail: "solution does not stabilise A - BK",
        });
    }
    Ok(CareSolution {
        p,
        k,
        relative_residual,
        sign_iterations,
        newton_steps,
        closed_loop_max_real,
    })
}

/// Riccati residual `A'P + PA - PGP + Q`.
pub fn care_residual(
    a: &DMatrix<f64>,
    g: &DMatrix<f64>,
    q: &DMatrix<f64>,
    p: &DMatrix<f64>,
) -> DMatrix<f64> {
    let atp = a.transpose() * p;
    &atp + atp.transpose() - p * g * p + q
}

/// Largest real part of the eigenvalues of a square matrix; `None` if Schur fails.
pub fn max_real_eigenvalue(m: &DMatrix<f64>) -> Option<f64> {
    let schur = Schur::try_new(m.clone(), f64::EPSILON, 10_000)?;
    let eigs = schur.complex_eigenvalues();
    Some(eigs.iter().map(|e| e.re).fold(f64::NEG_INFINITY, f64::max))
}

/// Solves the Lyapunov equation `Ac' X + X Ac = -C` by its Kronecker form.
/// Returns `None` when the operator is singular (eigenvalues of `Ac` with `l_i + l_j = 0`).
pub fn solve_lyapunov(ac: &DMatrix<f64>, c: &DMatrix<f64>) -> Option<DMatrix<f64>> {
    let n = ac.nrows();
    let eye = DMatrix::<f64>::identity(n, n);
    let act = ac.transpose();
    // vec(Ac' X) = (I (x) Ac') vec X, vec(X Ac) = (Ac' (x) I) vec X (column-major vec).
    let op = eye.kronecker(&act) + act.kronecker(&eye);
    let rhs = -DVector::from_column_slice(c.as_slice());
    let lu = LU::new(op);
    let x = lu.solve(&rhs)?;
    if !x.iter().all(|v| v.is_finite()) {
        return None;
    }
    Some(symmetrise(&DMatrix::from_column_slice(n, n, x.as_slice())))
}

fn check_shape(
    name: &'static str,
    mat: &DMatrix<f64>,
    rows: usize,
    cols: usize,
) -> Result<(), CareError> {
    if mat.nrows() == rows && mat.ncols() == cols {
        Ok(())
    } else {
        Err(CareError::DimensionMismatch {
            name,
            rows: mat.nrows(),
            cols: mat.ncols(),
            expected_rows: rows,
            expected_cols: cols,
        })
    }
}

fn all_finite(m: &DMatrix<f64>) -> bool {
    m.iter().all(|v| v.is_finite())
}

fn symmetrise(m: &DMatrix<f64>) -> DMatrix<f64> {
    (m + m.transpose()) * 0.5
}

fn is_symmetric(m: &DMatrix<f64>) -> bool {
    let scale = m.amax().max(f64::MIN_POSITIVE);
    (m - m.transpose()).amax() <= 1e-12 * scale
}

fn check_r(r: &DMatrix<f64>) -> Result<(), CareError> {
    if !is_symmetric(r) || r.clone().cholesky().is_none() {
        return Err(CareError::RNotPositiveDefinite);
    }
    Ok(())
}

fn check_q(q: &DMatrix<f64>) -> Result<(), CareError> {
    if !is_symmetric(q) {
        return Err(CareError::QNotPositiveSemidefinite);
    }
    let eigs = symmetrise(q).symmetric_eigenvalues();
    let scale = q.amax();
    if eigs.iter().any(|&e| e < -1e-12 * scale) {
        return Err(CareError::QNotPositiveSemidefinite);
    }
    Ok(())
}

/// 1-norm (largest absolute column sum).
fn norm1(m: &DMatrix<f64>) -> f64 {
    m.column_iter()
        .map(|c| c.iter().map(|v| v.abs()).sum::<f64>())
        .fold(0.0, f64::max)
}

/// Step 1: stabilising solution from the matrix sign function of the Hamiltonian.
fn sign_function_solution(
    a: &DMatrix<f64>,
    g: &DMatrix<f64>,
    q: &DMatrix<f64>,
    options: &CareOptions,
) -> Result<(DMatrix<f64>, usize), CareError> {
    let n = a.nrows();
    let n2 = 2 * n;
    let mut z = DMatrix::<f64>::zeros(n2, n2);
    z.view_mut((0, 0), (n, n)).copy_from(a);
    z.view_mut((0, n), (n, n)).copy_from(&(-g));
    z.view_mut((n, 0), (n, n)).copy_from(&(-q));
    z.view_mut((n, n), (n, n)).copy_from(&(-a.transpose()));

    let mut scaling = true;
    let mut iterations = 0;
    let mut last_change = f64::INFINITY;
    loop {
        if iterations >= options.max_sign_iterations {
            return Err(CareError::NotConverged {
                stage: "sign function",
                iterations,
                last: last_change,
            });
        }
        iterations += 1;
        let lu = LU::new(z.clone());
        // log|det Z| from the LU factors avoids overflow for large entries.
        let u = lu.u();
        let log_abs_det: f64 = u.diagonal().iter().map(|d| d.abs().ln()).sum();
        if !log_abs_det.is_finite() {
            return Err(CareError::NotStabilisable {
                detail: "Hamiltonian singular: eigenvalue at zero",
            });
        }
        let z_inv = lu.try_inverse().ok_or(CareError::NotStabilisable {
            detail: "Hamiltonian singular: eigenvalue at zero",
        })?;
        let c = if scaling {
            (-log_abs_det / n2 as f64).exp()
        } else {
            1.0
        };
        let z_next = (&z * c + z_inv / c) * 0.5;
        if !all_finite(&z_next) {
            return Err(CareError::NotStabilisable {
                detail: "sign iteration diverged: eigenvalues near the imaginary axis",
            });
        }
        last_change = norm1(&(&z_next - &z)) / norm1(&z_next).max(f64::MIN_POSITIVE);
        z = z_next;
        // Scaling speeds up the early iterations but spoils the final quadratic convergence.
        if last_change < 1e-2 {
            scaling = false;
        }
        if last_change <= options.sign_tolerance {
            break;
        }
        // Quadratic convergence stalls at round-off level; accept a change that no longer
        // decreases once it is already tiny.
        if !scaling && last_change < 1e-10 && iterations > 3 {
            let z_sq = &z * &z;
            let eye = DMatrix::<f64>::identity(n2, n2);
            if norm1(&(z_sq - eye)) < 1e-8 * norm1(&z).powi(2).max(1.0) {
                break;
            }
        }
    }

    // [W12; W22 + I] P = -[W11 + I; W21]
    let eye = DMatrix::<f64>::identity(n, n);
    let mut lhs = DMatrix::<f64>::zeros(n2, n);
    lhs.view_mut((0, 0), (n, n))
        .copy_from(&z.view((0, n), (n, n)));
    lhs.view_mut((n, 0), (n, n))
        .copy_from(&(z.view((n, n), (n, n)) + &eye));
    let mut rhs = DMatrix::<f64>::zeros(n2, n);
    rhs.view_mut((0, 0), (n, n))
        .copy_from(&(-(z.view((0, 0), (n, n)) + &eye)));
    rhs.view_mut((n, 0), (n, n))
        .copy_from(&(-z.view((n, 0), (n, n))));
    let svd =
        SVD::try_new(lhs, true, true, f64::EPSILON, 10_000).ok_or(CareError::NotConverged {
            stage: "sign function least squares",
            iterations,
            last: last_change,
        })?;
    let smax = svd.singular_values.max();
    let smin = svd.singular_values.min();
    if smin.is_nan() || smin <= 1e-12 * smax {
        return Err(CareError::NotStabilisable {
            detail: "stable subspace is not a graph [I; P]",
        });
    }
    let p = svd
        .solve(&rhs, 1e-14 * smax)
        .map_err(|_| CareError::NotStabilisable {
            detail: "stable subspace is not a graph [I; P]",
        })?;
    if !all_finite(&p) {
        return Err(CareError::NonFinite { name: "P" });
    }
    Ok((symmetrise(&p), iterations))
}

fn normalised_residual(
    a: &DMatrix<f64>,
    g: &DMatrix<f64>,
    q: &DMatrix<f64>,
    p: &DMatrix<f64>,
) -> (DMatrix<f64>, f64) {
    let res = care_residual(a, g, q, p);
    let atp = a.transpose() * p;
    let pgp = p * g * p;
    let scale = q.norm() + 2.0 * atp.norm() + pgp.norm();
    let rel = if scale > 0.0 {
        res.norm() / scale
    } else {
        res.norm()
    };
    (res, rel)
}

/// Step 2: Newton steps on the residual, keeping the best iterate.
fn newton_refine(
    a: &DMatrix<f64>,
    g: &DMatrix<f64>,
    q: &DMatrix<f64>,
    p0: DMatrix<f64>,
    options: &CareOptions,
) -> Result<(DMatrix<f64>, usize, f64), CareError> {
    let (mut res, mut rel) = normalised_residual(a, g, q, &p0);
    let mut p = p0;
    let mut steps = 0;
    while steps < options.max_newton_steps && rel > options.residual_tolerance {
        let ac = a - g * &p;
        let Some(delta) = solve_lyapunov(&ac, &res) else {
            break;
        };
        let p_next = symmetrise(&(&p + delta));
        let (res_next, rel_next) = normalised_residual(a, g, q, &p_next);
        steps += 1;
        if rel_next.is_nan() || rel_next >= rel {
            // Round-off floor reached: further steps only add noise.
            break;
        }
        p = p_next;
        res = res_next;
        rel = rel_next;
    }
    Ok((p, steps, rel))
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Matrix1, Matrix2, Matrix2x1};
    use proptest::prelude::*;

    fn dm(rows: usize, cols: usize, row_major: &[f64]) -> DMatrix<f64> {
        DMatrix::from_row_slice(rows, cols, row_major)
    }

    #[test]
    fn scalar_care_matches_closed_form() {
        // 2 a p - p^2 b^2 / r + q = 0  =>  p = r (a + sqrt(a^2 + b^2 q / r)) / b^2
        for &(a, b, q, r) in &[
            (1.0, 1.0, 1.0, 1.0),
            (-3.0, 0.5, 10.0, 0.1),
            (5.0, 2.0, 0.0, 1.0),
            (0.0, 1.0, 4.0, 0.25),
        ] {
            let sol = solve_care(
                &dm(1, 1, &[a]),
                &dm(1, 1, &[b]),
                &dm(1, 1, &[q]),
                &dm(1, 1, &[r]),
            )
            .unwrap();
            let expected = r * (a + (a * a + b * b * q / r).sqrt()) / (b * b);
            assert!(
                (sol.p[(0, 0)] - expected).abs() <= 1e-10 * expected.abs().max(1.0),
                "a={a} b={b} q={q} r={r}: p={} expected {expected}",
                sol.p[(0, 0)]
            );
            assert!(a - b * sol.k[(0, 0)] < 0.0);
        }
    }

    #[test]
    fn unstable_scalar_with_zero_weight_is_stabilised_by_mirror_pole() {
        // q = 0, a = 5: the stabilising solution moves the pole to -5, not the trivial p = 0.
        let sol = solve_care(
            &dm(1, 1, &[5.0]),
            &dm(1, 1, &[1.0]),
            &dm(1, 1, &[0.0]),
            &dm(1, 1, &[1.0]),
        )
        .unwrap();
        assert!((sol.closed_loop_max_real + 5.0).abs() < 1e-9);
    }

    #[test]
    fn double_integrator_matches_textbook_solution() {
        let a = Matrix2::new(0.0, 1.0, 0.0, 0.0);
        let b = Matrix2x1::new(0.0, 1.0);
        let (p, k) = solve_care_fixed(&a, &b, &Matrix2::identity(), &Matrix1::new(1.0)).unwrap();
        let s3 = 3f64.sqrt();
        let expected = Matrix2::new(s3, 1.0, 1.0, s3);
        assert!((p - expected).amax() < 1e-10, "P = {p}");
        assert!((k[(0, 0)] - 1.0).abs() < 1e-10 && (k[(0, 1)] - s3).abs() < 1e-10);
    }

    #[test]
    fn uncontrollable_unstable_mode_is_reported_not_stabilisable() {
        let a = dm(2, 2, &[1.0, 0.0, 0.0, -1.0]);
        let b = dm(2, 1, &[0.0, 1.0]);
        let err = solve_care(&a, &b, &DMatrix::identity(2, 2), &dm(1, 1, &[1.0])).unwrap_err();
        assert!(
            matches!(err, CareError::NotStabilisable { .. }),
            "got {err:?}"
        );
    }

    #[test]
    fn undetectable_mode_on_imaginary_axis_is_rejected() {
        // A = 0, Q = 0: the Hamiltonian has a double eigenvalue at 0.
        let err = solve_care(
            &dm(1, 1, &[0.0]),
            &dm(1, 1, &[1.0]),
            &dm(1, 1, &[0.0]),
            &dm(1, 1, &[1.0]),
        )
        .unwrap_err();
        assert!(
            matches!(err, CareError::NotStabilisable { .. }),
            "got {err:?}"
        );
    }

    #[test]
    fn bad_inputs_give_typed_errors() {
        let a = DMatrix::identity(2, 2);
        let b = dm(2, 1, &[0.0, 1.0]);
        let q = DMatrix::identity(2, 2);
        assert_eq!(
            solve_care(&a, &b, &q, &dm(1, 1, &[0.0])).unwrap_err(),
            CareError::RNotPositiveDefinite
        );
        assert_eq!(
            solve_care(&a, &b, &q, &dm(1, 1, &[-1.0])).unwrap_err(),
            CareError::RNotPositiveDefinite
        );
        assert_eq!(
            solve_care(&a, &b, &dm(2, 2, &[1.0, 0.0, 0.0, -1.0]), &dm(1, 1, &[1.0])).unwrap_err(),
            CareError::QNotPositiveSemidefinite
        );
        assert_eq!(
            solve_care(&a, &b, &dm(2, 2, &[1.0, 0.5, 0.0, 1.0]), &dm(1, 1, &[1.0])).unwrap_err(),
            CareError::QNotPositiveSemidefinite
        );
        assert!(matches!(
            solve_care(&a, &dm(3, 1, &[0.0, 1.0, 0.0]), &q, &dm(1, 1, &[1.0])).unwrap_err(),
            CareError::DimensionMismatch { name: "b", .. }
        ));
        assert_eq!(
            solve_care(
                &dm(2, 2, &[f64::NAN, 0.0, 0.0, 1.0]),
                &b,
                &q,
                &dm(1, 1, &[1.0])
            )
            .unwrap_err(),
            CareError::NonFinite { name: "a" }
        );
    }

    #[test]
    fn lyapunov_solution_satisfies_equation() {
        let ac = dm(3, 3, &[-1.0, 2.0, 0.0, 0.0, -3.0, 1.0, 0.5, 0.0, -2.0]);
        let c = dm(3, 3, &[2.0, 0.1, 0.0, 0.1, 1.0, 0.3, 0.0, 0.3, 4.0]);
        let x = solve_lyapunov(&ac, &c).unwrap();
        let res = ac.transpose() * &x + &x * &ac + &c;
        assert!(res.amax() < 1e-12, "residual {res}");
    }

    /// Badly scaled 6-state electromechanical system like seed 000's gantry (l1 = 0.2 m),
    /// with the A matrix printed in the seed after Table 1.
    fn seed000_printed_system() -> (DMatrix<f64>, DMatrix<f64>) {
        #[rustfmt::skip]
        let a = dm(6, 6, &[
            0.0, 0.0, 1.0, 0.0, 0.0, 0.0,
            0.0, 0.0, 0.0, 1.0, 0.0, 0.0,
            -5627.0, 5627.0, -0.286, 0.057, 3.486, -0.697,
            16881.0, -16881.0, 0.057, -0.971, -0.697, 11.85,
            0.0, 0.0, -9783.0, 0.0, -1657.0, 0.0,
            0.0, 0.0, 0.0, -9783.0, 0.0, -1657.0,
        ]);
        let mut b = DMatrix::zeros(6, 2);
        b[(4, 0)] = 1.0 / 5.07e-3;
        b[(5, 1)] = 1.0 / 5.07e-3;
        (a, b)
    }

    #[test]
    fn badly_scaled_gantry_like_system_has_small_residual_and_stable_closed_loop() {
        let (a, b) = seed000_printed_system();
        let q = DMatrix::from_diagonal(&DVector::from_column_slice(&[
            500.0, 500.0, 1.0, 1.0, 0.1, 0.1,
        ]));
        let r = DMatrix::identity(2, 2) * 0.02;
        let sol = solve_care(&a, &b, &q, &r).unwrap();
        let g = &b * r.clone().try_inverse().unwrap() * b.transpose();
        let res = care_residual(&a, &g, &q, &sol.p);
        assert!(
            res.norm() < 1e-8 * q.norm(),
            "residual {} vs ||Q|| {}",
            res.norm(),
            q.norm()
        );
        assert!(sol.closed_loop_max_real < 0.0);
        // P is symmetric positive definite (Q > 0 and the pair is observable).
        assert!(sol.p.clone().cholesky().is_some());
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]
        #[test]
        fn random_controllable_systems_are_solved(
            a_entries in proptest::collection::vec(-3.0f64..3.0, 16),
            b_entries in proptest::collection::vec(-2.0f64..2.0, 8),
            q_diag in proptest::collection::vec(0.01f64..100.0, 4),
            r_diag in proptest::collection::vec(0.01f64..10.0, 2),
        ) {
            let a = DMatrix::from_row_slice(4, 4, &a_entries);
            // B = [I2; random] keeps (A, B) controllable whatever A is... not always, so
            // the test only requires success when the pair is numerically controllable.
            let mut b = DMatrix::zeros(4, 2);
            b[(0, 0)] = 1.0;
            b[(1, 1)] = 1.0;
            for (idx, v) in b_entries.iter().take(4).enumerate() {
                b[(2 + idx / 2, idx % 2)] = *v;
            }
            let mut ctrb = DMatrix::zeros(4, 8);
            let mut akb = b.clone();
            for blk in 0..4 {
                ctrb.view_mut((0, 2 * blk), (4, 2)).copy_from(&akb);
                akb = &a * akb;
            }
            let sv = ctrb.singular_values();
            prop_assume!(sv.min() > 1e-3 * sv.max());
            let q = DMatrix::from_diagonal(&DVector::from_vec(q_diag));
            let r = DMatrix::from_diagonal(&DVector::from_vec(r_diag));
            let sol = solve_care(&a, &b, &q, &r).unwrap();
            let g = &b * r.clone().try_inverse().unwrap() * b.transpose();
            let res = care_residual(&a, &g, &q, &sol.p);
            prop_assert!(res.norm() < 1e-9 * q.norm().max(sol.p.norm()), "residual {}", res.norm());
            prop_assert!(sol.closed_loop_max_real < 0.0);
            prop_assert!(sol.p.symmetric_eigenvalues().min() > 0.0);
        }
    }
}
