//! Seed 000's Gantry Synchronization LQR (GSLQR) gain design from the 6-state model.
//!
//! Design (seed 000, eqs. (18)-(30)): the error state is
//! `eps = x - x_d = (y1 - yd, y2 - yd, y1', y2', i1, i2)` with `x_d = (yd, yd, 0, 0, 0, 0)`;
//! the gain is `K = R^-1 B' P` with `P` the stabilising solution of the Riccati equation
//! (29) for `A(l1), B` of eq. (11), `Q = diag(q)`, `R = r I2`; the law
//! ([`crate::gslqr::Gslqr`]) is `u = -K eps` (30).
//!
//! This is offline code (`hil design gslqr`, and the `gslqr`, `gslqr-ff` laws when they are
//! built), kept apart from the law so that the law configuration ([`crate::config`]), whose
//! error wraps [`DesignError`], depends on no law module. [`crate::gslqr`] re-exports it all.
//!
//! ```
//! use controllers::gslqr_design::design_gslqr;
//! use models::gantry6::Gantry6Params;
//! let k = design_gslqr(&Gantry6Params::table1(), 0.2, [500.0, 500.0, 1.0, 1.0, 0.1, 0.1], 0.02)
//!     .unwrap();
//! assert!(k[(0, 0)] > 0.0); // position error on Y1 pushes Y1 back
//! ```

use models::gantry6::{linear_matrices, Gantry6Params};
use nalgebra::{DMatrix, SMatrix, Schur};
use serde::Serialize;

use crate::care::{solve_care, CareError};

/// Seed 000's weights for the step (34) experiments: `Q = diag(500, 500, 1, 1, 0.1, 0.1)`.
pub const SEED_Q_DIAG: [f64; 6] = [500.0, 500.0, 1.0, 1.0, 0.1, 0.1];
/// Seed 000's input weight for the step (34) experiments: `R = 0.02 I2`.
pub const SEED_R: f64 = 0.02;
/// Tolerance on `l1 + l2 = L` \[m\].
pub const LENGTH_TOLERANCE_M: f64 = 1e-9;

/// Why a GSLQR gain could not be designed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DesignError {
    /// The centroid distance `l1` is not strictly inside the beam.
    #[error("l1 (--l1) = {l1_m} m must lie strictly between 0 and the crossbeam length L = {length_m} m")]
    CentroidOutsideBeam {
        /// Given `l1` \[m\].
        l1_m: f64,
        /// Crossbeam length `L` of the parameters \[m\].
        length_m: f64,
    },
    /// `l1 + l2` differs from the crossbeam length of the model parameters.
    #[error(
        "l2 (--l2) = {l2_m} m: l1 + l2 = {sum_m} m but the crossbeam length is L = {length_m} m; \
         pass --l2 {expected_l2_m:.6} or omit --l2"
    )]
    LengthMismatch {
        /// Given `l1` \[m\].
        l1_m: f64,
        /// Given `l2` \[m\].
        l2_m: f64,
        /// `l1 + l2` \[m\].
        sum_m: f64,
        /// Crossbeam length `L` \[m\].
        length_m: f64,
        /// `L - l1` \[m\].
        expected_l2_m: f64,
    },
    /// A state weight is negative or not finite.
    #[error("q (--q) weight {index} = {value} must be finite and >= 0")]
    InvalidStateWeight {
        /// Index 0..6 in `(eps1, eps2, y1', y2', i1, i2)`.
        index: usize,
        /// Given value.
        value: f64,
    },
    /// The weight list does not have one entry per state.
    #[error("q (--q): expected 6 weights, got {got}")]
    WrongWeightCount {
        /// Number of weights given.
        got: usize,
    },
    /// A weight in a comma-separated list is not a number.
    #[error("q (--q): weight {index} ({text:?}) is not a number")]
    UnparsableWeight {
        /// Position in the list.
        index: usize,
        /// The offending text.
        text: String,
    },
    /// The input weight is not positive and finite.
    #[error("r (--r) = {value} must be finite and > 0")]
    InvalidInputWeight {
        /// Given value.
        value: f64,
    },
    /// The Riccati equation has no usable solution for these parameters.
    #[error("Riccati equation")]
    Care(#[from] CareError),
}

/// A GSLQR design request in the form the CLI takes it (`hil design gslqr`).
#[derive(Debug, Clone, PartialEq)]
pub struct GslqrDesignRequest {
    /// Distance from Y1 to the centroid, `l1` \[m\].
    pub l1_m: f64,
    /// Distance from Y2 to the centroid, `l2` \[m\]. Optional: it is only checked against
    /// `L - l1` (the crossbeam length stays the model's `beam_length_m`, because `J` in
    /// eq. (4) and `A` depend on it and silently changing it would change the plant).
    pub l2_m: Option<f64>,
    /// Diagonal of `Q` for `(eps1, eps2, y1', y2', i1, i2)`.
    pub q_diag: [f64; 6],
    /// `R = r I2`.
    pub r: f64,
}

/// A complex number as `[re, im]` for JSON output.
pub type ComplexPair = [f64; 2];

/// The result of a design, serialisable for `hil design gslqr --json`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct GslqrDesign {
    /// Law name (`gslqr`).
    pub law: &'static str,
    /// Model the design used (`gantry6`).
    pub model: &'static str,
    /// `l1` \[m\].
    pub l1_m: f64,
    /// `l2 = L - l1` \[m\].
    pub l2_m: f64,
    /// Crossbeam length `L` \[m\].
    pub length_m: f64,
    /// Diagonal of `Q`.
    pub q_diag: [f64; 6],
    /// `R = r I2`.
    pub r: f64,
    /// Order of the error state the gain multiplies.
    pub state: [&'static str; 6],
    /// Gain `K` (2 x 6), row-major: `k[drive][state]`, `u = -K eps` \[V per SI unit\].
    pub k: [[f64; 6]; 2],
    /// Eigenvalues of `A - B K` \[1/s\], sorted by real part (slowest first).
    pub closed_loop_poles: Vec<ComplexPair>,
    /// Normalised Riccati residual of the solution.
    pub care_relative_residual: f64,
}

impl GslqrDesign {
    /// The design as `hil design gslqr` prints it: gain rows, closed-loop poles, residual.
    pub fn render_text(&self) -> String {
        use std::fmt::Write;
        let mut out = String::new();
        // Writing to a String cannot fail.
        let _ = writeln!(
            out,
            "GSLQR gain K (u = -K eps), gantry6, l1 = {:.4} m, l2 = {:.4} m, Q = diag({:?}), R = {} I",
            self.l1_m, self.l2_m, self.q_diag, self.r
        );
        let _ = writeln!(out, "state order: {}", self.state.join(", "));
        for (drive_idx, row) in self.k.iter().enumerate() {
            let cells: Vec<String> = row.iter().map(|v| format!("{v:>12.4}")).collect();
            let _ = writeln!(out, "  u{} : {}", drive_idx + 1, cells.join(" "));
        }
        let _ = writeln!(out, "closed-loop poles (1/s):");
        for [re, im] in &self.closed_loop_poles {
            let _ = writeln!(out, "  {re:>12.3} {im:+12.3}i");
        }
        let _ = writeln!(
            out,
            "relative CARE residual: {:.2e}",
            self.care_relative_residual
        );
        out
    }
}

/// Names of the error-state components, in order.
pub const ERROR_STATE_NAMES: [&str; 6] = [
    "y1_m - yd_m",
    "y2_m - yd_m",
    "y1_m_s",
    "y2_m_s",
    "i1_a",
    "i2_a",
];

/// Parses a comma-separated weight list such as `500,500,1,1,0.1,0.1` (for `--q`).
pub fn parse_q_diag(text: &str) -> Result<[f64; 6], DesignError> {
    let parts: Vec<&str> = text.split(',').map(str::trim).collect();
    if parts.len() != 6 {
        return Err(DesignError::WrongWeightCount { got: parts.len() });
    }
    let mut q = [0.0; 6];
    for (index, part) in parts.iter().enumerate() {
        q[index] = part.parse().map_err(|_| DesignError::UnparsableWeight {
            index,
            text: (*part).to_string(),
        })?;
    }
    Ok(q)
}

fn validate(
    params: &Gantry6Params,
    l1_m: f64,
    q_diag: &[f64; 6],
    r: f64,
) -> Result<(), DesignError> {
    let length_m = params.beam_length_m;
    if !(l1_m.is_finite() && l1_m > 0.0 && l1_m < length_m) {
        return Err(DesignError::CentroidOutsideBeam { l1_m, length_m });
    }
    for (index, &value) in q_diag.iter().enumerate() {
        if !(value.is_finite() && value >= 0.0) {
            return Err(DesignError::InvalidStateWeight { index, value });
        }
    }
    if !(r.is_finite() && r > 0.0) {
        return Err(DesignError::InvalidInputWeight { value: r });
    }
    Ok(())
}

fn solve(
    params: &Gantry6Params,
    l1_m: f64,
    q_diag: [f64; 6],
    r: f64,
) -> Result<(SMatrix<f64, 2, 6>, crate::care::CareSolution, DMatrix<f64>), DesignError> {
    validate(params, l1_m, &q_diag, r)?;
    // seed 000, eq. (11): the error dynamics eps' = A eps + B u equal the state dynamics
    // because x_d' = (yd', yd', 0, ...) is treated as an exogenous signal (and A x_d = 0
    // for equal positions: the spring only sees y2 - y1).
    let (a, b) = linear_matrices(params, l1_m);
    let a = DMatrix::from_column_slice(6, 6, a.as_slice());
    let b = DMatrix::from_column_slice(6, 2, b.as_slice());
    let q = DMatrix::from_diagonal(&nalgebra::DVector::from_column_slice(&q_diag));
    let r_mat = DMatrix::identity(2, 2) * r;
    let sol = solve_care(&a, &b, &q, &r_mat)?;
    // seed 000, eq. (30): k_GSLQR = R^-1 B' P.
    let k = SMatrix::<f64, 2, 6>::from_column_slice(sol.k.as_slice());
    let closed_loop = a - b * &sol.k;
    Ok((k, sol, closed_loop))
}

/// GSLQR gain `K = R^-1 B' P` for the gantry at `l1_m` (seed 000, eqs. (29)-(30)), with
/// `Q = diag(q_diag)` and `R = r I2`.
pub fn design_gslqr(
    params: &Gantry6Params,
    l1_m: f64,
    q_diag: [f64; 6],
    r: f64,
) -> Result<SMatrix<f64, 2, 6>, DesignError> {
    solve(params, l1_m, q_diag, r).map(|(k, _, _)| k)
}

/// Documented integral weight of the GSLQR integral option (`integral_weight`): the seed's
/// position weight 500 times the square of the seed design's slowest closed-loop pole,
/// 3.13 rad/s at `l1 = 0.2 m` (`hil design gslqr`), so that the integral of the error is
/// weighted like the error itself on the time scale the loop already settles on.
pub const DOCUMENTED_INTEGRAL_WEIGHT: f64 = 500.0 * 3.13 * 3.13;

/// GSLQR with integral action: the LQR of the augmented system `(eps, z)`, `z' = (eps1,
/// eps2)`, with `Q = diag(q_diag, q_int, q_int)` and `R = r I2`; returns the gain on `eps`
/// and the gain on `z` (`u = -K eps - K_i z`). Not in seed 000: an option for plants that
/// differ from the nominal model (a constant force such as friction leaves the plain GSLQR
/// with a steady error).
pub fn design_gslqr_integral(
    params: &Gantry6Params,
    l1_m: f64,
    q_diag: [f64; 6],
    r: f64,
    q_int: f64,
) -> Result<(SMatrix<f64, 2, 6>, SMatrix<f64, 2, 2>), DesignError> {
    validate(params, l1_m, &q_diag, r)?;
    if !(q_int.is_finite() && q_int > 0.0) {
        return Err(DesignError::InvalidStateWeight {
            index: 6,
            value: q_int,
        });
    }
    let (a6, b6) = linear_matrices(params, l1_m);
    let mut a = SMatrix::<f64, 8, 8>::zeros();
    a.fixed_view_mut::<6, 6>(0, 0).copy_from(&a6);
    a[(6, 0)] = 1.0;
    a[(7, 1)] = 1.0;
    let mut b = SMatrix::<f64, 8, 2>::zeros();
    b.fixed_view_mut::<6, 2>(0, 0).copy_from(&b6);
    let mut q = SMatrix::<f64, 8, 8>::zeros();
    for (idx, weight) in q_diag.iter().enumerate() {
        q[(idx, idx)] = *weight;
    }
    q[(6, 6)] = q_int;
    q[(7, 7)] = q_int;
    let r_mat = SMatrix::<f64, 2, 2>::identity() * r;
    let (_p, k) = crate::care::solve_care_fixed(&a, &b, &q, &r_mat)?;
    Ok((
        k.fixed_view::<2, 6>(0, 0).into_owned(),
        k.fixed_view::<2, 2>(0, 6).into_owned(),
    ))
}

/// Full design with diagnostics for `hil design gslqr`; checks `l1 + l2 = L` when `l2` is
/// given (see [`GslqrDesignRequest::l2_m`]).
pub fn design_gslqr_report(
    params: &Gantry6Params,
    request: &GslqrDesignRequest,
) -> Result<GslqrDesign, DesignError> {
    let length_m = params.beam_length_m;
    if let Some(l2_m) = request.l2_m {
        let sum_m = request.l1_m + l2_m;
        let within_tolerance = (sum_m - length_m).abs() <= LENGTH_TOLERANCE_M;
        if !within_tolerance {
            return Err(DesignError::LengthMismatch {
                l1_m: request.l1_m,
                l2_m,
                sum_m,
                length_m,
                expected_l2_m: length_m - request.l1_m,
            });
        }
    }
    let (k, sol, closed_loop) = solve(params, request.l1_m, request.q_diag, request.r)?;
    let mut poles: Vec<ComplexPair> = Schur::try_new(closed_loop, f64::EPSILON, 10_000)
        .map(|s| {
            s.complex_eigenvalues()
                .iter()
                .map(|c| [c.re, c.im])
                .collect()
        })
        .unwrap_or_default();
    poles.sort_by(|x, y| y[0].total_cmp(&x[0]).then(x[1].total_cmp(&y[1])));
    let mut rows = [[0.0; 6]; 2];
    for (drive_idx, row) in rows.iter_mut().enumerate() {
        for (state_idx, v) in row.iter_mut().enumerate() {
            *v = k[(drive_idx, state_idx)];
        }
    }
    Ok(GslqrDesign {
        law: "gslqr",
        model: "gantry6",
        l1_m: request.l1_m,
        l2_m: length_m - request.l1_m,
        length_m,
        q_diag: request.q_diag,
        r: request.r,
        state: ERROR_STATE_NAMES,
        k: rows,
        closed_loop_poles: poles,
        care_relative_residual: sol.relative_residual,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::care::care_residual;

    fn table1() -> Gantry6Params {
        Gantry6Params::table1()
    }

    #[test]
    fn gain_satisfies_riccati_and_stabilises_for_seed_load_positions() {
        for l1_m in [0.2, 0.4, 0.5] {
            let params = table1();
            let (k, sol, closed_loop) = solve(&params, l1_m, SEED_Q_DIAG, SEED_R).unwrap();
            let (a, b) = linear_matrices(&params, l1_m);
            let a = DMatrix::from_column_slice(6, 6, a.as_slice());
            let b = DMatrix::from_column_slice(6, 2, b.as_slice());
            let q = DMatrix::from_diagonal(&nalgebra::DVector::from_column_slice(&SEED_Q_DIAG));
            let g = &b * &b.transpose() / SEED_R;
            let res = care_residual(&a, &g, &q, &sol.p);
            assert!(
                res.norm() < 1e-8 * q.norm(),
                "l1={l1_m}: residual {}",
                res.norm()
            );
            assert!(crate::care::max_real_eigenvalue(&closed_loop).unwrap() < 0.0);
            // K = R^-1 B' P: only the current rows of B are non-zero.
            let expected_k = b.transpose() * &sol.p / SEED_R;
            for i in 0..2 {
                for j in 0..6 {
                    assert!((k[(i, j)] - expected_k[(i, j)]).abs() < 1e-9 * expected_k.amax());
                }
            }
        }
    }

    #[test]
    fn centred_load_gives_mirror_symmetric_gain() {
        // With l1 = l2 the plant is symmetric under swapping Y1 and Y2, so K must be too.
        let k = design_gslqr(&table1(), 0.4, SEED_Q_DIAG, SEED_R).unwrap();
        let swap = |j: usize| [1, 0, 3, 2, 5, 4][j];
        for j in 0..6 {
            assert!(
                (k[(0, j)] - k[(1, swap(j))]).abs() < 1e-7 * k.amax(),
                "K = {k}"
            );
        }
    }

    #[test]
    fn moving_the_load_towards_y1_changes_the_gain_asymmetrically() {
        let k = design_gslqr(&table1(), 0.2, SEED_Q_DIAG, SEED_R).unwrap();
        assert!(
            (k[(0, 0)] - k[(1, 1)]).abs() > 1e-3 * k[(0, 0)].abs(),
            "K = {k}"
        );
    }

    #[test]
    fn length_mismatch_names_the_flag() {
        let err = design_gslqr_report(
            &table1(),
            &GslqrDesignRequest {
                l1_m: 0.2,
                l2_m: Some(0.5),
                q_diag: SEED_Q_DIAG,
                r: SEED_R,
            },
        )
        .unwrap_err();
        let text = err.to_string();
        assert!(text.contains("--l2") && text.contains("0.6"), "{text}");
        // Within tolerance is accepted, and the report carries row-major K.
        let ok = design_gslqr_report(
            &table1(),
            &GslqrDesignRequest {
                l1_m: 0.2,
                l2_m: Some(0.6000000000001),
                q_diag: SEED_Q_DIAG,
                r: SEED_R,
            },
        )
        .unwrap();
        let k = design_gslqr(&table1(), 0.2, SEED_Q_DIAG, SEED_R).unwrap();
        assert_eq!(ok.k[1][4], k[(1, 4)]);
        let json = serde_json::to_value(&ok).unwrap();
        assert_eq!(json["k"].as_array().unwrap().len(), 2);
        assert_eq!(json["k"][0].as_array().unwrap().len(), 6);
        assert!(ok.closed_loop_poles.iter().all(|p| p[0] < 0.0));
    }

    #[test]
    fn bad_design_inputs_are_typed_errors() {
        let p = table1();
        assert!(matches!(
            design_gslqr(&p, 0.8, SEED_Q_DIAG, SEED_R),
            Err(DesignError::CentroidOutsideBeam { .. })
        ));
        assert!(matches!(
            design_gslqr(&p, f64::NAN, SEED_Q_DIAG, SEED_R),
            Err(DesignError::CentroidOutsideBeam { .. })
        ));
        assert!(matches!(
            design_gslqr(&p, 0.2, [500.0, -1.0, 1.0, 1.0, 0.1, 0.1], SEED_R),
            Err(DesignError::InvalidStateWeight { index: 1, .. })
        ));
        assert!(matches!(
            design_gslqr(&p, 0.2, SEED_Q_DIAG, 0.0),
            Err(DesignError::InvalidInputWeight { .. })
        ));
        assert_eq!(
            parse_q_diag("500,500,1,1,0.1").unwrap_err().to_string(),
            "q (--q): expected 6 weights, got 5"
        );
        assert!(matches!(
            parse_q_diag("500,500,1,x,0.1,0.1"),
            Err(DesignError::UnparsableWeight { index: 3, .. })
        ));
        assert_eq!(parse_q_diag("500, 500,1,1,0.1,0.1").unwrap(), SEED_Q_DIAG);
    }
}
