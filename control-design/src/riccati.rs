//! Algebraic Riccati and Lyapunov equations, solved robustly with nalgebra.
//!
//! - CARE `A'P + PA - P B R^-1 B' P + Q = 0`: the Hamiltonian matrix's sign function
//!   (Newton iteration with determinant scaling; sound for unstable A), then
//!   Newton-Kleinman refinement (Kleinman 1968), each step a Lyapunov solve.
//! - DARE `P = A'PA - A'PB (R + B'PB)^-1 B'PA + Q`: the structure-preserving doubling
//!   algorithm (Chu et al. 2004), then Hewer's refinement (Hewer 1971).
//!
//! Every solution is checked: residual, symmetry, positive definiteness, and a stable
//! closed loop. A solution that fails a check is an error, never a silent result.

use nalgebra::{DMatrix, DVector};

/// Why a Riccati equation could not be solved.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum RiccatiError {
    /// Input dimensions do not fit together.
    #[error("dimensions do not fit: {0}")]
    Dimensions(&'static str),
    /// A matrix that must be invertible is singular (e.g. R, or an iterate).
    #[error("singular matrix in {0}")]
    Singular(&'static str),
    /// The iteration did not converge (no stabilising solution: not stabilisable or not
    /// detectable, or eigenvalues on the boundary).
    #[error("{method} did not converge in {iterations} iterations")]
    NoConvergence {
        /// Which iteration.
        method: &'static str,
        /// How many it ran.
        iterations: usize,
    },
    /// The solution failed a check.
    #[error("solution check failed: {0}")]
    Check(String),
}

/// A checked Riccati solution.
#[derive(Clone, Debug, PartialEq)]
pub struct RiccatiSolution {
    /// The stabilising solution P (symmetric positive definite).
    pub p: DMatrix<f64>,
    /// The optimal gain: `R^-1 B' P` (CARE) or `(R + B'PB)^-1 B'PA` (DARE); u = -K x.
    pub k: DMatrix<f64>,
    /// Residual norm relative to the size of the equation's terms.
    pub relative_residual: f64,
    /// Smallest eigenvalue of P.
    pub min_eig_p: f64,
    /// Largest real part (CARE) or modulus (DARE) of the closed-loop eigenvalues.
    pub closed_loop_margin: f64,
}

fn check_dims(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
) -> Result<(), RiccatiError> {
    let n = a.nrows();
    if a.ncols() != n
        || b.nrows() != n
        || q.shape() != (n, n)
        || r.shape() != (b.ncols(), b.ncols())
    {
        return Err(RiccatiError::Dimensions("A n×n, B n×m, Q n×n, R m×m"));
    }
    Ok(())
}

fn sym(m: &DMatrix<f64>) -> DMatrix<f64> {
    (m + m.transpose()) * 0.5
}

/// Solves `A' X + X A = -C` (continuous Lyapunov) by the Kronecker form.
pub fn lyapunov(a: &DMatrix<f64>, c: &DMatrix<f64>) -> Result<DMatrix<f64>, RiccatiError> {
    let n = a.nrows();
    let i = DMatrix::<f64>::identity(n, n);
    let at = a.transpose();
    // vec(A'X + XA) = (I ⊗ A' + A' ⊗ I) vec(X) for column-major vec.
    let m = i.kronecker(&at) + at.kronecker(&i);
    let rhs = DVector::from_column_slice((-c).as_slice());
    let x = m
        .lu()
        .solve(&rhs)
        .ok_or(RiccatiError::Singular("Lyapunov equation"))?;
    Ok(sym(&DMatrix::from_column_slice(n, n, x.as_slice())))
}

/// Solves `X = A' X A + C` (discrete Lyapunov, Stein equation) by the Kronecker form.
pub fn stein(a: &DMatrix<f64>, c: &DMatrix<f64>) -> Result<DMatrix<f64>, RiccatiError> {
    let n = a.nrows();
    let at = a.transpose();
    let m = DMatrix::<f64>::identity(n * n, n * n) - at.kronecker(&at);
    let rhs = DVector::from_column_slice(c.as_slice());
    let x = m
        .lu()
        .solve(&rhs)
        .ok_or(RiccatiError::Singular("Stein equation"))?;
    Ok(sym(&DMatrix::from_column_slice(n, n, x.as_slice())))
}

/// Matrix sign function by the scaled Newton iteration (Higham, Functions of Matrices, 5.3).
fn sign(h: &DMatrix<f64>) -> Result<DMatrix<f64>, RiccatiError> {
    let n = h.nrows() as f64;
    let mut z = h.clone();
    for _ in 0..100 {
        let det = z.determinant().abs();
        if det == 0.0 || !det.is_finite() {
            return Err(RiccatiError::Singular(
                "sign iteration (eigenvalue on the imaginary axis?)",
            ));
        }
        let c = det.powf(-1.0 / n);
        let inv = (&z * c)
            .try_inverse()
            .ok_or(RiccatiError::Singular("sign iteration"))?;
        let next = (&z * c + inv) * 0.5;
        let change = (&next - &z).norm() / next.norm();
        z = next;
        if change < 1e-13 {
            return Ok(z);
        }
    }
    Err(RiccatiError::NoConvergence {
        method: "matrix sign iteration",
        iterations: 100,
    })
}

fn max_real_eig(m: &DMatrix<f64>) -> f64 {
    m.complex_eigenvalues()
        .iter()
        .map(|c| c.re)
        .fold(f64::NEG_INFINITY, f64::max)
}

/// Largest eigenvalue modulus.
pub fn spectral_radius(m: &DMatrix<f64>) -> f64 {
    m.complex_eigenvalues()
        .iter()
        .map(|c| c.norm())
        .fold(0.0, f64::max)
}

/// Smallest eigenvalue of a symmetric matrix.
pub fn min_sym_eig(m: &DMatrix<f64>) -> f64 {
    sym(m)
        .symmetric_eigenvalues()
        .iter()
        .copied()
        .fold(f64::INFINITY, f64::min)
}

/// Solves the continuous algebraic Riccati equation for the stabilising P.
pub fn care(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
) -> Result<RiccatiSolution, RiccatiError> {
    check_dims(a, b, q, r)?;
    let n = a.nrows();
    let r_inv = r.clone().try_inverse().ok_or(RiccatiError::Singular("R"))?;
    let g = b * &r_inv * b.transpose();
    // Hamiltonian H = [A -G; -Q -A'].
    let mut h = DMatrix::<f64>::zeros(2 * n, 2 * n);
    h.view_mut((0, 0), (n, n)).copy_from(a);
    h.view_mut((0, n), (n, n)).copy_from(&(-&g));
    h.view_mut((n, 0), (n, n)).copy_from(&(-q));
    h.view_mut((n, n), (n, n)).copy_from(&(-a.transpose()));
    let w = sign(&h)?;
    // P solves [W12; W22 + I] P = -[W11 + I; W21] (Roberts 1971), in the least-squares sense.
    let i = DMatrix::<f64>::identity(n, n);
    let mut lhs = DMatrix::<f64>::zeros(2 * n, n);
    lhs.view_mut((0, 0), (n, n))
        .copy_from(&w.view((0, n), (n, n)));
    lhs.view_mut((n, 0), (n, n))
        .copy_from(&(w.view((n, n), (n, n)) + &i));
    let mut rhs = DMatrix::<f64>::zeros(2 * n, n);
    rhs.view_mut((0, 0), (n, n))
        .copy_from(&(-(w.view((0, 0), (n, n)) + &i)));
    rhs.view_mut((n, 0), (n, n))
        .copy_from(&(-w.view((n, 0), (n, n))));
    let mut p = sym(&lhs
        .svd(true, true)
        .solve(&rhs, 1e-14)
        .map_err(|_| RiccatiError::Singular("sign-function solve"))?);
    // Newton-Kleinman: (A - G P_k)' P + P (A - G P_k) = -(Q + P_k G P_k).
    for _ in 0..50 {
        let acl = a - &g * &p;
        let next = lyapunov(&acl, &(q + &p * &g * &p))?;
        let change = (&next - &p).norm() / next.norm().max(f64::MIN_POSITIVE);
        p = next;
        if change < 1e-15 {
            break;
        }
    }
    let k = &r_inv * b.transpose() * &p;
    let res = a.transpose() * &p + &p * a - &p * &g * &p + q;
    let scale = 2.0 * (a.transpose() * &p).norm() + (&p * &g * &p).norm() + q.norm();
    let mut s = finish(p, k, res.norm() / scale)?;
    s.closed_loop_margin = max_real_eig(&(a - b * &s.k));
    check_stable(s, false)
}

/// Checks symmetry, definiteness and the residual of a solution.
fn finish(
    p: DMatrix<f64>,
    k: DMatrix<f64>,
    relative_residual: f64,
) -> Result<RiccatiSolution, RiccatiError> {
    let asym = (&p - p.transpose()).norm() / p.norm().max(f64::MIN_POSITIVE);
    if asym > 1e-12 {
        return Err(RiccatiError::Check(format!(
            "P is not symmetric (relative asymmetry {asym:.2e})"
        )));
    }
    let min_eig_p = min_sym_eig(&p);
    if min_eig_p.is_nan() || min_eig_p <= 0.0 {
        return Err(RiccatiError::Check(format!(
            "P is not positive definite (smallest eigenvalue {min_eig_p:.3e})"
        )));
    }
    if relative_residual.is_nan() || relative_residual >= 1e-9 {
        return Err(RiccatiError::Check(format!(
            "relative residual {relative_residual:.2e} is not below 1e-9"
        )));
    }
    Ok(RiccatiSolution {
        p,
        k,
        relative_residual,
        min_eig_p,
        closed_loop_margin: f64::NAN,
    })
}

fn check_stable(s: RiccatiSolution, discrete: bool) -> Result<RiccatiSolution, RiccatiError> {
    let ok = if discrete {
        s.closed_loop_margin < 1.0
    } else {
        s.closed_loop_margin < 0.0
    };
    if !ok {
        let what = if discrete {
            "spectral radius"
        } else {
            "largest real part"
        };
        return Err(RiccatiError::Check(format!(
            "closed loop is not stable ({what} {:.6})",
            s.closed_loop_margin
        )));
    }
    Ok(s)
}

/// Solves the discrete algebraic Riccati equation for the stabilising P.
pub fn dare(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
) -> Result<RiccatiSolution, RiccatiError> {
    check_dims(a, b, q, r)?;
    let n = a.nrows();
    let i = DMatrix::<f64>::identity(n, n);
    let r_inv = r.clone().try_inverse().ok_or(RiccatiError::Singular("R"))?;
    // SDA: A_{k+1} = A_k W A_k, G_{k+1} = G_k + A_k W G_k A_k', H_{k+1} = H_k + A_k' H_k W A_k,
    // with W = (I + G_k H_k)^-1; H_k -> P.
    let (mut ak, mut gk, mut hk) = (a.clone(), b * &r_inv * b.transpose(), q.clone());
    let mut converged = false;
    for _ in 0..100 {
        let w = (&i + &gk * &hk)
            .try_inverse()
            .ok_or(RiccatiError::Singular("doubling iteration"))?;
        let a_next = &ak * &w * &ak;
        let g_next = &gk + &ak * &w * &gk * ak.transpose();
        let h_next = &hk + ak.transpose() * &hk * &w * &ak;
        let change = (&h_next - &hk).norm() / h_next.norm().max(f64::MIN_POSITIVE);
        ak = a_next;
        gk = sym(&g_next);
        hk = sym(&h_next);
        if change < 1e-15 {
            converged = true;
            break;
        }
    }
    if !converged {
        return Err(RiccatiError::NoConvergence {
            method: "doubling iteration",
            iterations: 100,
        });
    }
    let gain = |p: &DMatrix<f64>| -> Result<DMatrix<f64>, RiccatiError> {
        let s = r + b.transpose() * p * b;
        Ok(s.try_inverse().ok_or(RiccatiError::Singular("R + B'PB"))? * b.transpose() * p * a)
    };
    let mut p = hk;
    // Hewer: P_{k+1} = A_k' P_{k+1} A_k + Q + K_k' R K_k with A_k = A - B K_k.
    for _ in 0..50 {
        let k = gain(&p)?;
        let acl = a - b * &k;
        let next = stein(&acl, &(q + k.transpose() * r * &k))?;
        let change = (&next - &p).norm() / next.norm().max(f64::MIN_POSITIVE);
        p = next;
        if change < 1e-15 {
            break;
        }
    }
    let k = gain(&p)?;
    let apb = a.transpose() * &p * b;
    let s_inv = (r + b.transpose() * &p * b)
        .try_inverse()
        .ok_or(RiccatiError::Singular("R + B'PB"))?;
    let quad = &apb * &s_inv * apb.transpose();
    let res = a.transpose() * &p * a - &quad + q - &p;
    let scale = (a.transpose() * &p * a).norm() + quad.norm() + q.norm() + p.norm();
    let mut s = finish(p, k, res.norm() / scale)?;
    s.closed_loop_margin = spectral_radius(&(a - b * &s.k));
    check_stable(s, true)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn m(rows: usize, cols: usize, v: &[f64]) -> DMatrix<f64> {
        DMatrix::from_row_slice(rows, cols, v)
    }

    fn close(a: &DMatrix<f64>, b: &DMatrix<f64>, tol: f64) {
        let err = (a - b).norm() / b.norm();
        assert!(err < tol, "relative error {err:.3e}\n{a}\n{b}");
    }

    #[test]
    fn care_double_integrator_closed_form() {
        // x'' = u, Q = I, R = 1: P = [[sqrt3, 1], [1, sqrt3]], K = [1, sqrt3]
        // (Anderson & Moore, Optimal Control, the double-integrator example).
        let s = care(
            &m(2, 2, &[0., 1., 0., 0.]),
            &m(2, 1, &[0., 1.]),
            &DMatrix::identity(2, 2),
            &m(1, 1, &[1.]),
        )
        .unwrap();
        let r3 = 3f64.sqrt();
        close(&s.p, &m(2, 2, &[r3, 1., 1., r3]), 1e-12);
        close(&s.k, &m(1, 2, &[1., r3]), 1e-12);
        assert!(s.relative_residual < 1e-12);
    }

    #[test]
    fn care_unstable_third_order_against_scipy() {
        // Open loop has an eigenvalue at about +3.3. Reference: SciPy 1.17.1
        // scipy.linalg.solve_continuous_are(A, B, Q, R) on the same matrices.
        let a = m(3, 3, &[0., 1., 0., 0., 0., 1., -1., 2., 3.]);
        let s = care(
            &a,
            &m(3, 1, &[0., 0., 1.]),
            &DMatrix::from_diagonal(&DVector::from_vec(vec![1., 2., 3.])),
            &m(1, 1, &[0.5]),
        )
        .unwrap();
        let reference = m(
            3,
            3,
            &[
                5.985109036627455,
                6.283770702354932,
                0.3660254037844366,
                6.283770702354932,
                12.53238696785778,
                3.8781540442364983,
                0.3660254037844366,
                3.8781540442364983,
                4.2619113027460696,
            ],
        );
        close(&s.p, &reference, 1e-10);
    }

    #[test]
    fn care_ill_conditioned_by_similarity() {
        // Two decoupled scalar problems with r = 1 and the closed form
        // p_i = a_i + sqrt(a_i^2 + q_i) = q_i / (sqrt(a_i^2 + q_i) - a_i) (no cancellation),
        // a_i = 1 and -100, q_i = 1e4 and 1, then mixed by T with cond(T) ~ 1e3:
        // A' = T A T^-1, B' = T B, Q' = T^-T Q T^-1 has P' = T^-T P T^-1 exactly.
        // cond(P') is about 1e10.
        let (a1, a2, q1, q2) = (1.0f64, -100.0f64, 1e4f64, 1.0f64);
        let p = |a: f64, q: f64| q / ((a * a + q).sqrt() - a);
        let pd = DMatrix::from_diagonal(&DVector::from_vec(vec![p(a1, q1), p(a2, q2)]));
        let t = m(2, 2, &[1., 1., 0., 1e-3]);
        let ti = t.clone().try_inverse().unwrap();
        let a = &t * DMatrix::from_diagonal(&DVector::from_vec(vec![a1, a2])) * &ti;
        let b = t.clone();
        let q = ti.transpose() * DMatrix::from_diagonal(&DVector::from_vec(vec![q1, q2])) * &ti;
        let s = care(&a, &b, &q, &DMatrix::identity(2, 2)).unwrap();
        let reference = ti.transpose() * pd * &ti;
        let cond = reference.symmetric_eigenvalues().amax() / min_sym_eig(&reference);
        assert!(cond > 1e9, "{cond:e}");
        close(&s.p, &reference, 1e-7);
    }

    #[test]
    fn dare_scalar_closed_form() {
        // x+ = 2x + u, q = r = 1: p = 4p - 4p^2/(1+p) + 1, i.e. p^2 - 4p - 1 = 0, p = 2 + sqrt5.
        let s = dare(
            &m(1, 1, &[2.]),
            &m(1, 1, &[1.]),
            &m(1, 1, &[1.]),
            &m(1, 1, &[1.]),
        )
        .unwrap();
        assert!((s.p[(0, 0)] - (2. + 5f64.sqrt())).abs() < 1e-12);
        assert!(s.closed_loop_margin < 1.0);
    }

    #[test]
    fn dare_against_scipy() {
        // References: SciPy 1.17.1 scipy.linalg.solve_discrete_are on the same matrices.
        let s = dare(
            &m(2, 2, &[1., 1., 0., 1.]),
            &m(2, 1, &[0., 1.]),
            &DMatrix::identity(2, 2),
            &m(1, 1, &[1.]),
        )
        .unwrap();
        close(
            &s.p,
            &m(
                2,
                2,
                &[
                    2.9471229667070054,
                    2.3692054070924575,
                    2.3692054070924575,
                    4.6131342609961665,
                ],
            ),
            1e-12,
        );
        let a = m(3, 3, &[1.1, 0.2, 0., 0., 0.9, 0.1, 0.05, 0., 1.2]);
        let b = m(3, 2, &[0., 1., 1., 0., 0.5, 0.5]);
        let q = DMatrix::from_diagonal(&DVector::from_vec(vec![1., 1., 10.]));
        let r = DMatrix::from_diagonal(&DVector::from_vec(vec![1., 0.1]));
        let s = dare(&a, &b, &q, &r).unwrap();
        let reference = m(
            3,
            3,
            &[
                20.603276254307268,
                21.71826833847252,
                -45.190059420359574,
                21.71826833847252,
                25.698708264173543,
                -50.20646200441728,
                -45.190059420359574,
                -50.20646200441728,
                114.8066769725404,
            ],
        );
        close(&s.p, &reference, 1e-10);
    }

    #[test]
    fn unstabilisable_systems_are_errors() {
        // x' = x with no input authority: no stabilising solution.
        let e = care(
            &m(1, 1, &[1.]),
            &m(1, 1, &[0.]),
            &m(1, 1, &[1.]),
            &m(1, 1, &[1.]),
        );
        assert!(e.is_err(), "{e:?}");
        let e = dare(
            &m(1, 1, &[2.]),
            &m(1, 1, &[0.]),
            &m(1, 1, &[1.]),
            &m(1, 1, &[1.]),
        );
        assert!(e.is_err(), "{e:?}");
        assert!(matches!(
            care(
                &m(2, 2, &[0.; 4]),
                &m(1, 1, &[1.]),
                &m(1, 1, &[1.]),
                &m(1, 1, &[1.])
            ),
            Err(RiccatiError::Dimensions(_))
        ));
    }

    #[test]
    fn lyapunov_solvers() {
        let a = m(2, 2, &[-1., 2., 0., -3.]);
        let c = DMatrix::identity(2, 2);
        let x = lyapunov(&a, &c).unwrap();
        close(&(a.transpose() * &x + &x * &a), &(-&c), 1e-13);
        let ad = &a * 0.2;
        let y = stein(&ad, &c).unwrap();
        close(&(ad.transpose() * &y * &ad + &c), &y, 1e-13);
    }
}
