//! Linear matrix inequalities, written as affine matrix expressions in a decision vector
//! and solved as semidefinite programs by clarabel's positive-semidefinite cone.
//!
//! An [`Affine`] is `C + sum_j x_j F_j`; a [`Problem`] asks `F(x) >= 0` (positive
//! semidefinite) for each of its LMIs and minimises `c'x`. Every answer can be checked
//! without the solver: [`Problem::value`] evaluates an LMI at a point, and
//! [`Problem::farkas`] checks a certificate of infeasibility against the LMIs' own
//! matrices.

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverStatus, SupportedConeT,
};
use nalgebra::DMatrix;

/// An affine matrix expression `c + sum_j x_j coef[j]` in the decision vector x.
#[derive(Clone, Debug)]
pub struct Affine {
    /// The constant part.
    pub c: DMatrix<f64>,
    /// One matrix per decision variable (all of c's shape).
    pub coef: Vec<DMatrix<f64>>,
}

impl Affine {
    /// A constant of `n` variables.
    pub fn constant(c: DMatrix<f64>, n: usize) -> Self {
        let coef = vec![DMatrix::zeros(c.nrows(), c.ncols()); n];
        Self { c, coef }
    }

    /// A zero matrix.
    pub fn zeros(rows: usize, cols: usize, n: usize) -> Self {
        Self::constant(DMatrix::zeros(rows, cols), n)
    }

    /// Rows.
    pub fn nrows(&self) -> usize {
        self.c.nrows()
    }

    /// Columns.
    pub fn ncols(&self) -> usize {
        self.c.ncols()
    }

    fn map(&self, f: impl Fn(&DMatrix<f64>) -> DMatrix<f64>) -> Self {
        Self {
            c: f(&self.c),
            coef: self.coef.iter().map(f).collect(),
        }
    }

    /// `m * self`.
    pub fn left(&self, m: &DMatrix<f64>) -> Self {
        self.map(|a| m * a)
    }

    /// `self * m`.
    pub fn right(&self, m: &DMatrix<f64>) -> Self {
        self.map(|a| a * m)
    }

    /// `s * self`.
    pub fn scale(&self, s: f64) -> Self {
        self.map(|a| a * s)
    }

    /// The transpose.
    pub fn t(&self) -> Self {
        self.map(|a| a.transpose())
    }

    /// `self + other`.
    pub fn add(&self, other: &Self) -> Self {
        Self {
            c: &self.c + &other.c,
            coef: self
                .coef
                .iter()
                .zip(&other.coef)
                .map(|(a, b)| a + b)
                .collect(),
        }
    }

    /// `self - other`.
    pub fn sub(&self, other: &Self) -> Self {
        self.add(&other.scale(-1.0))
    }

    /// A block matrix of expressions, row by row (each row's blocks share their row count,
    /// each column's their column count).
    pub fn blocks(rows: &[Vec<Affine>]) -> Self {
        let n = rows[0][0].coef.len();
        let heights: Vec<usize> = rows.iter().map(|r| r[0].nrows()).collect();
        let widths: Vec<usize> = rows[0].iter().map(Affine::ncols).collect();
        let (h, w) = (heights.iter().sum(), widths.iter().sum());
        let mut out = Self::zeros(h, w, n);
        let mut r0 = 0;
        for (row, &bh) in rows.iter().zip(&heights) {
            let mut c0 = 0;
            for (blk, &bw) in row.iter().zip(&widths) {
                out.c.view_mut((r0, c0), (bh, bw)).copy_from(&blk.c);
                for (o, b) in out.coef.iter_mut().zip(&blk.coef) {
                    o.view_mut((r0, c0), (bh, bw)).copy_from(b);
                }
                c0 += bw;
            }
            r0 += bh;
        }
        out
    }

    /// A 1x1 expression times the n x n identity.
    pub fn times_identity(&self, n: usize) -> Self {
        let eye = DMatrix::<f64>::identity(n, n);
        self.map(|a| &eye * a[(0, 0)])
    }

    /// The value at x.
    pub fn at(&self, x: &[f64]) -> DMatrix<f64> {
        self.coef
            .iter()
            .zip(x)
            .fold(self.c.clone(), |acc, (f, &xj)| acc + f * xj)
    }
}

/// Hands out decision variables.
#[derive(Debug, Default)]
pub struct Vars {
    n: usize,
    shapes: Vec<Shape>,
}

#[derive(Clone, Copy, Debug)]
enum Shape {
    Sym {
        n: usize,
        first: usize,
    },
    Full {
        rows: usize,
        cols: usize,
        first: usize,
    },
}

/// A variable handed out by [`Vars`], to be made an expression once all are known.
#[derive(Clone, Copy, Debug)]
pub struct Var(usize);

impl Vars {
    /// A symmetric n x n matrix variable (n(n+1)/2 scalars).
    pub fn sym(&mut self, n: usize) -> Var {
        self.push(Shape::Sym { n, first: self.n }, n * (n + 1) / 2)
    }

    /// A full rows x cols matrix variable.
    pub fn full(&mut self, rows: usize, cols: usize) -> Var {
        self.push(
            Shape::Full {
                rows,
                cols,
                first: self.n,
            },
            rows * cols,
        )
    }

    fn push(&mut self, s: Shape, count: usize) -> Var {
        self.shapes.push(s);
        self.n += count;
        Var(self.shapes.len() - 1)
    }

    /// How many scalars in all.
    pub fn count(&self) -> usize {
        self.n
    }

    /// The variable as an expression over all the variables.
    pub fn expr(&self, v: Var) -> Affine {
        match self.shapes[v.0] {
            Shape::Sym { n, first } => {
                let mut e = Affine::zeros(n, n, self.n);
                let mut k = first;
                for j in 0..n {
                    for i in 0..=j {
                        e.coef[k][(i, j)] = 1.0;
                        e.coef[k][(j, i)] = 1.0;
                        k += 1;
                    }
                }
                e
            }
            Shape::Full { rows, cols, first } => {
                let mut e = Affine::zeros(rows, cols, self.n);
                for i in 0..rows {
                    for j in 0..cols {
                        e.coef[first + i * cols + j][(i, j)] = 1.0;
                    }
                }
                e
            }
        }
    }

    /// The variable's value in a solution.
    pub fn value(&self, v: Var, x: &[f64]) -> DMatrix<f64> {
        self.expr(v).at(x)
    }
}

/// minimise c'x subject to each LMI being positive semidefinite.
#[derive(Clone, Debug)]
pub struct Problem {
    /// The objective.
    pub c: Vec<f64>,
    /// The LMIs (each symmetric in every coefficient).
    pub lmis: Vec<Affine>,
}

/// What the solver said.
#[derive(Clone, Debug)]
pub struct Solution {
    /// Clarabel's status, as its name.
    pub status: String,
    /// Solved to full or reduced accuracy.
    pub solved: bool,
    /// A certificate of primal infeasibility was returned.
    pub infeasible: bool,
    /// The primal point.
    pub x: Vec<f64>,
    /// The dual point, one symmetric matrix per LMI (a Farkas certificate when infeasible).
    pub duals: Vec<DMatrix<f64>>,
    /// Interior-point iterations.
    pub iterations: u32,
}

/// A Farkas certificate checked against the LMIs: W_b >= 0 with sum_b <F_j^b, W_b> = 0 for
/// every variable j and sum_b <C^b, W_b> < 0, which no x can satisfy.
#[derive(Clone, Debug, serde::Serialize)]
pub struct FarkasCheck {
    /// max_j |sum_b <F_j^b, W_b>|, relative to |sum_b <C^b, W_b>|.
    pub relative_residual: f64,
    /// sum_b <C^b, W_b> (negative for a certificate), the W normalised to unit trace.
    pub objective: f64,
    /// The smallest eigenvalue over the W_b (unit trace in all), >= -tolerance.
    pub min_eigenvalue: f64,
    /// The three hold to 1e-6.
    pub valid: bool,
}

const SQRT2: f64 = std::f64::consts::SQRT_2;

/// Upper triangle, column by column, off-diagonals times sqrt 2: clarabel's PSD vector.
fn svec(m: &DMatrix<f64>) -> Vec<f64> {
    let n = m.nrows();
    let mut v = Vec::with_capacity(n * (n + 1) / 2);
    for j in 0..n {
        for i in 0..=j {
            v.push(if i == j {
                m[(i, j)]
            } else {
                SQRT2 * 0.5 * (m[(i, j)] + m[(j, i)])
            });
        }
    }
    v
}

fn smat(v: &[f64], n: usize) -> DMatrix<f64> {
    let mut m = DMatrix::zeros(n, n);
    let mut k = 0;
    for j in 0..n {
        for i in 0..=j {
            let x = if i == j { v[k] } else { v[k] / SQRT2 };
            m[(i, j)] = x;
            m[(j, i)] = x;
            k += 1;
        }
    }
    m
}

fn inner(a: &DMatrix<f64>, b: &DMatrix<f64>) -> f64 {
    a.component_mul(b).sum()
}

impl Problem {
    /// Solves it (quietly).
    pub fn solve(&self) -> Result<Solution, String> {
        let n = self.c.len();
        let (mut rows, mut cols, mut vals, mut b) = (vec![], vec![], vec![], vec![]);
        let mut cones = vec![];
        for lmi in &self.lmis {
            let r0 = b.len();
            b.extend(svec(&lmi.c));
            for (j, f) in lmi.coef.iter().enumerate() {
                for (k, v) in svec(f).into_iter().enumerate() {
                    if v != 0.0 {
                        rows.push(r0 + k);
                        cols.push(j);
                        vals.push(-v);
                    }
                }
            }
            cones.push(SupportedConeT::PSDTriangleConeT(lmi.nrows()));
        }
        let a = CscMatrix::new_from_triplets(b.len(), n, rows, cols, vals);
        let p = CscMatrix::zeros((n, n));
        let settings = DefaultSettingsBuilder::default()
            .verbose(false)
            .max_iter(500)
            .build()
            .map_err(|e| format!("solver settings: {e}"))?;
        let mut solver = DefaultSolver::new(&p, &self.c, &a, &b, &cones, settings)
            .map_err(|e| format!("setting up the SDP: {e:?}"))?;
        solver.solve();
        let sol = &solver.solution;
        let mut duals = vec![];
        let mut r0 = 0;
        for lmi in &self.lmis {
            let m = lmi.nrows();
            let len = m * (m + 1) / 2;
            duals.push(smat(&sol.z[r0..r0 + len], m));
            r0 += len;
        }
        Ok(Solution {
            status: format!("{:?}", sol.status),
            solved: matches!(
                sol.status,
                SolverStatus::Solved | SolverStatus::AlmostSolved
            ),
            infeasible: matches!(
                sol.status,
                SolverStatus::PrimalInfeasible | SolverStatus::AlmostPrimalInfeasible
            ),
            x: sol.x.clone(),
            duals,
            iterations: sol.iterations,
        })
    }

    /// LMI `i` at x.
    pub fn value(&self, i: usize, x: &[f64]) -> DMatrix<f64> {
        self.lmis[i].at(x)
    }

    /// Checks `duals` as a certificate that no x satisfies every LMI.
    pub fn farkas(&self, duals: &[DMatrix<f64>]) -> FarkasCheck {
        let trace: f64 = duals.iter().map(DMatrix::trace).sum();
        let w: Vec<DMatrix<f64>> = duals.iter().map(|d| d / trace.abs().max(1e-300)).collect();
        let objective: f64 = self.lmis.iter().zip(&w).map(|(l, w)| inner(&l.c, w)).sum();
        let residual = (0..self.c.len())
            .map(|j| {
                self.lmis
                    .iter()
                    .zip(&w)
                    .map(|(l, w)| inner(&l.coef[j], w))
                    .sum::<f64>()
                    .abs()
            })
            .fold(0.0, f64::max);
        let min_eigenvalue = w
            .iter()
            .map(super::riccati::min_sym_eig)
            .fold(f64::INFINITY, f64::min);
        let relative_residual = residual / objective.abs().max(1e-300);
        FarkasCheck {
            relative_residual,
            objective,
            min_eigenvalue,
            valid: objective < 0.0 && relative_residual < 1e-6 && min_eigenvalue > -1e-6,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn svec_and_smat_are_inverse_and_keep_the_inner_product() {
        let a = DMatrix::from_row_slice(3, 3, &[1.0, 2.0, 3.0, 2.0, 5.0, 6.0, 3.0, 6.0, 9.0]);
        let b = DMatrix::from_row_slice(3, 3, &[4.0, -1.0, 0.5, -1.0, 2.0, 7.0, 0.5, 7.0, 1.0]);
        assert_eq!(smat(&svec(&a), 3), a);
        let dot: f64 = svec(&a).iter().zip(svec(&b)).map(|(x, y)| x * y).sum();
        assert!((dot - inner(&a, &b)).abs() < 1e-12);
    }

    #[test]
    fn smallest_eigenvalue_as_an_sdp() {
        // max t s.t. M - t I >= 0 gives the smallest eigenvalue of M.
        let m = DMatrix::from_row_slice(2, 2, &[2.0, 1.0, 1.0, 3.0]);
        let lmi = Affine {
            c: m,
            coef: vec![-DMatrix::identity(2, 2)],
        };
        let p = Problem {
            c: vec![-1.0],
            lmis: vec![lmi],
        };
        let s = p.solve().expect("solves");
        assert!(s.solved, "{}", s.status);
        let want = (5.0 - 5f64.sqrt()) / 2.0;
        assert!((s.x[0] - want).abs() < 1e-6, "{} vs {want}", s.x[0]);
    }

    #[test]
    fn an_infeasible_lmi_comes_with_a_checked_certificate() {
        // x >= 1 and -x >= 0 (as 1x1 LMIs) cannot both hold.
        let mut v = Vars::default();
        let x = v.sym(1);
        let x = v.expr(x);
        let one = Affine::constant(DMatrix::from_element(1, 1, 1.0), 1);
        let p = Problem {
            c: vec![0.0],
            lmis: vec![x.sub(&one), x.scale(-1.0)],
        };
        let s = p.solve().expect("solves");
        assert!(s.infeasible, "{}", s.status);
        let f = p.farkas(&s.duals);
        assert!(f.valid, "{f:?}");
        // The same duals do not certify a feasible problem.
        let q = Problem {
            c: vec![0.0],
            lmis: vec![x.sub(&one), x.scale(1.0)],
        };
        assert!(!q.farkas(&s.duals).valid);
    }
}
