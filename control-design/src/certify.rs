//! `design --certify`: a common quadratic Lyapunov function V = x'Px for the four
//! partitions' closed loops, the seed paper's theorem made a computation.
//!
//! Two loops are certified:
//! - the continuous loop of the paper: `A_i' P + P A_i <= -2 alpha P` for every partition,
//!   the best common decay rate alpha found by bisection (stable under arbitrary switching
//!   when alpha > 0);
//! - the loop as it runs: ZOH at the cycle period, the controller's integrator, one period
//!   of PDO delay, `A_i' P A_i <= lambda^2 P`, the best common lambda (stable under
//!   arbitrary switching when lambda < 1), beside each partition's own spectral radius,
//!   which no common function can beat.
//!
//! The search runs in scaled states (a diagonal similarity that balances the closed-loop
//! matrices: raw units put 1e8 between the Lyapunov matrices' eigenvalues), normalised by
//! `P >= I` and minimising the bound t of `P <= t I` (the best-conditioned P at that rate).
//! The answer is checked outside the solver: each partition's rate under the returned P,
//! computed from P's Cholesky factor in raw units, is what is reported; an infeasible rate
//! comes with the solver's dual certificate checked against the LMIs' own matrices.
//!
//! What it covers: the linearised switched dynamics of the four partitions under arbitrary
//! switching. What it does not: stiction at zero velocity (the sticking motor is not one of
//! the four linear models), the torque clamp, encoder and torque quantisation, and the
//! impact map when the gap closes.

use nalgebra::{DMatrix, DVector};
use plant_model::{Partition, PlantParams};
use serde::Serialize;

use super::lmi::{Affine, FarkasCheck, Problem, Vars};
use super::lq::{self, Gains};
use super::riccati::spectral_radius;

/// The loop certified.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum LoopKind {
    /// dx/dt = A x: rate alpha, V decays as exp(-2 alpha t).
    Continuous,
    /// x+ = A x: rate lambda, V decays as lambda^2k.
    Sampled,
}

/// What the certificate covers, and what it does not (as the report prints it).
pub const COVERS: &str = "the linearised switched dynamics of the four partitions, under arbitrary switching between them";
/// What it leaves to the runs.
pub const DOES_NOT_COVER: &str = "stiction at zero velocity, the torque clamp, quantisation, and the impact map when the gap closes";

/// One partition's part of a certificate.
#[derive(Clone, Debug, Serialize)]
pub struct PartitionCertificate {
    /// The partition (absent for matrices given directly).
    pub partition: Option<Partition>,
    /// The closed-loop matrix the certificate is for (raw units, row-major).
    pub closed_loop: Vec<Vec<f64>>,
    /// Its own rate: spectral radius (sampled) or -max Re(eig) (continuous).
    pub own_rate: f64,
    /// Its rate under the common P (checked outside the solver): the P-norm of A (sampled)
    /// or -max eig of the P-normalised A'P + PA over 2 (continuous).
    pub rate_under_p: f64,
    /// Smallest eigenvalue of the P-normalised LMI at the stability bound
    /// (`I - L^-1 A'PA L^-T` or `-L^-1 (A'P + PA) L^-T`, P = LL'): positive where V
    /// strictly decreases in this partition.
    pub lmi_min_eig: f64,
}

/// A common quadratic Lyapunov function, or the proof that none exists.
#[derive(Clone, Debug, Serialize)]
pub struct CommonLyapunov {
    /// Continuous or sampled.
    pub kind: LoopKind,
    /// A common P proves stability under arbitrary switching.
    pub feasible: bool,
    /// The best common rate, as checked: alpha [1/s] (continuous) or lambda (sampled).
    pub rate: f64,
    /// The best rate any common P can have is at least as slow as the slowest partition's.
    pub slowest_own_rate: f64,
    /// Per partition.
    pub partitions: Vec<PartitionCertificate>,
    /// P (raw units, row-major), normalised to a smallest eigenvalue of 1.
    #[serde(rename = "P")]
    pub p: Vec<Vec<f64>>,
    /// Its eigenvalues, ascending.
    pub p_eigenvalues: Vec<f64>,
    /// Their ratio.
    pub p_condition: f64,
    /// The diagonal state scaling the search ran in (x_raw = D x_scaled).
    pub scaling: Vec<f64>,
    /// The condition number of P in the scaled states.
    pub scaled_p_condition: f64,
    /// Where no common P exists: the solver's certificate of that at the stability bound,
    /// checked against the LMIs.
    pub infeasibility: Option<FarkasCheck>,
    /// SDPs solved.
    pub solves: usize,
}

/// Both certificates of a gain set, as `design --certify --json` prints them.
#[derive(Clone, Debug, Serialize)]
pub struct Certification {
    /// The gains.
    pub gains: Gains,
    /// Cycle period \[s\].
    pub period_s: f64,
    /// The continuous loop of the paper (3 states; K_U not part of it).
    pub continuous: CommonLyapunov,
    /// The loop as it runs (4 states: q_M, qdot_M, q_I, tau_{k-1}).
    pub sampled: CommonLyapunov,
    /// What the certificate covers.
    pub covers: &'static str,
    /// What it does not.
    pub does_not_cover: &'static str,
}

fn rows(m: &DMatrix<f64>) -> Vec<Vec<f64>> {
    (0..m.nrows())
        .map(|r| m.row(r).iter().copied().collect())
        .collect()
}

/// A diagonal similarity that balances the off-diagonal entries of sum |A_i| (Osborne's
/// iteration, in powers of two so that it is exact).
pub fn balance(mats: &[DMatrix<f64>]) -> DVector<f64> {
    let n = mats[0].nrows();
    let abs = mats
        .iter()
        .fold(DMatrix::<f64>::zeros(n, n), |acc, m| acc + m.abs());
    let mut d = DVector::from_element(n, 1.0);
    for _ in 0..100 {
        let mut done = true;
        for i in 0..n {
            let (mut c, mut r) = (0.0, 0.0);
            for j in (0..n).filter(|&j| j != i) {
                c += abs[(j, i)] * d[i] / d[j];
                r += abs[(i, j)] * d[j] / d[i];
            }
            if c == 0.0 || r == 0.0 {
                continue;
            }
            let f = (r / c).sqrt().log2().round().exp2();
            if f != 1.0 && (c * f + r / f) < 0.95 * (c + r) {
                d[i] *= f;
                done = false;
            }
        }
        if done {
            break;
        }
    }
    d
}

/// The decay rate of V = x'Px under x+ = A x (sampled) or dx/dt = A x (continuous), and
/// the smallest eigenvalue of the P-normalised LMI at the stability bound.
fn rate_under(kind: LoopKind, a: &DMatrix<f64>, p: &DMatrix<f64>) -> Option<(f64, f64)> {
    let l = p.clone().cholesky()?.l();
    let l_inv = l.clone().try_inverse()?;
    match kind {
        LoopKind::Sampled => {
            // ||L' A L^-T||_2 = lambda with x'A'PAx <= lambda^2 x'Px.
            let m = l.transpose() * a * l_inv.transpose();
            let mtm = m.transpose() * &m;
            let top = mtm.symmetric_eigenvalues().max();
            Some((top.max(0.0).sqrt(), 1.0 - top))
        }
        LoopKind::Continuous => {
            let m = &l_inv * (a.transpose() * p + p * a) * l_inv.transpose();
            let m = (&m + m.transpose()) * 0.5;
            let top = m.symmetric_eigenvalues().max();
            Some((-top / 2.0, -top))
        }
    }
}

/// A partition's own rate: spectral radius, or -max Re(eig).
fn own_rate(kind: LoopKind, a: &DMatrix<f64>) -> f64 {
    match kind {
        LoopKind::Sampled => spectral_radius(a),
        LoopKind::Continuous => -a
            .complex_eigenvalues()
            .iter()
            .map(|c| c.re)
            .fold(f64::NEG_INFINITY, f64::max),
    }
}

/// The LMIs at `rate` in scaled states: P - I >= 0, t I - P >= 0, and per partition the
/// decrease condition. Variables: P (symmetric), then t.
fn problem(kind: LoopKind, scaled: &[DMatrix<f64>], rate: f64) -> (Problem, Vars, super::lmi::Var) {
    let n = scaled[0].nrows();
    let mut v = Vars::default();
    let pv = v.sym(n);
    let tv = v.full(1, 1);
    let p = v.expr(pv);
    let t = v.expr(tv);
    let eye = DMatrix::<f64>::identity(n, n);
    let ti = t.times_identity(n);
    let mut lmis = vec![p.sub(&Affine::constant(eye.clone(), v.count())), ti.sub(&p)];
    for a in scaled {
        lmis.push(match kind {
            LoopKind::Sampled => p.scale(rate * rate).sub(&p.left(&a.transpose()).right(a)),
            LoopKind::Continuous => p
                .left(&a.transpose())
                .add(&p.right(a))
                .add(&p.scale(2.0 * rate))
                .scale(-1.0),
        });
    }
    let mut c = vec![0.0; v.count()];
    c[v.count() - 1] = 1.0;
    (Problem { c, lmis }, v, pv)
}

/// A common quadratic Lyapunov function for the matrices `a` (raw units), with the best
/// common rate; `partitions` names them (or not).
pub fn common_lyapunov(
    kind: LoopKind,
    a: &[DMatrix<f64>],
    partitions: &[Option<Partition>],
) -> CommonLyapunov {
    let d = balance(a);
    let dm = DMatrix::from_diagonal(&d);
    let dinv = DMatrix::from_diagonal(&d.map(|x| 1.0 / x));
    let scaled: Vec<DMatrix<f64>> = a.iter().map(|m| &dinv * m * &dm).collect();
    let n = a[0].nrows();
    let own: Vec<f64> = a.iter().map(|m| own_rate(kind, m)).collect();
    let (slowest, lo, hi) = bracket(kind, &own, &scaled);
    // In scaled states, P = I is a certificate at the safe end of the bracket.
    let (best_scaled, mut solves) = bisect(kind, &scaled, lo, hi);
    // Back to raw units, normalised to a smallest eigenvalue of 1.
    let p_raw = &dinv * &best_scaled * &dinv;
    let p_raw = (&p_raw + p_raw.transpose()) * 0.5;
    let eig_raw = p_raw.symmetric_eigenvalues();
    let p_raw = p_raw / eig_raw.min();
    let mut p_eigenvalues: Vec<f64> = p_raw.symmetric_eigenvalues().iter().copied().collect();
    p_eigenvalues.sort_by(f64::total_cmp);
    let scaled_eigs = best_scaled.symmetric_eigenvalues();
    let parts: Vec<PartitionCertificate> = a
        .iter()
        .zip(&own)
        .zip(partitions)
        .map(|((m, &own_rate), &partition)| {
            let (rate_under_p, lmi_min_eig) =
                rate_under(kind, m, &p_raw).unwrap_or((f64::NAN, f64::NAN));
            PartitionCertificate {
                partition,
                closed_loop: rows(m),
                own_rate,
                rate_under_p,
                lmi_min_eig,
            }
        })
        .collect();
    let rate = match kind {
        LoopKind::Sampled => parts.iter().map(|p| p.rate_under_p).fold(0.0, f64::max),
        LoopKind::Continuous => parts
            .iter()
            .map(|p| p.rate_under_p)
            .fold(f64::INFINITY, f64::min),
    };
    let feasible = match kind {
        LoopKind::Sampled => rate < 1.0,
        LoopKind::Continuous => rate > 0.0,
    };
    let infeasibility = (!feasible).then(|| {
        solves += 1;
        dual_certificate(kind, &scaled)
    });
    CommonLyapunov {
        kind,
        feasible,
        rate,
        slowest_own_rate: slowest,
        partitions: parts,
        p: rows(&p_raw),
        p_condition: p_eigenvalues[n - 1] / p_eigenvalues[0],
        p_eigenvalues,
        scaling: d.iter().copied().collect(),
        scaled_p_condition: scaled_eigs.max() / scaled_eigs.min(),
        infeasibility,
        solves,
    }
}

/// The bracket of the best common rate to bisect: (the slowest partition's own rate, the
/// end where a P exists, the end past which none can).
fn bracket(kind: LoopKind, own: &[f64], scaled: &[DMatrix<f64>]) -> (f64, f64, f64) {
    match kind {
        LoopKind::Sampled => {
            let slowest = own.iter().copied().fold(0.0, f64::max);
            let norm = scaled
                .iter()
                .map(|m| (m.transpose() * m).symmetric_eigenvalues().max().sqrt())
                .fold(0.0, f64::max);
            (slowest, slowest, norm.max(slowest) * (1.0 + 1e-9) + 1e-12)
        }
        LoopKind::Continuous => {
            let slowest = own.iter().copied().fold(f64::INFINITY, f64::min);
            let sym = scaled
                .iter()
                .map(|m| ((m + m.transpose()) * 0.5).symmetric_eigenvalues().max())
                .fold(f64::NEG_INFINITY, f64::max);
            // P = I holds at alpha = -max eig(sym A); no P beats the slowest partition.
            (slowest, -sym - 1e-12, slowest)
        }
    }
}

/// Bisection on the rate between `lo` and `hi`: the best P found (in scaled states) and the
/// solves it took. P = I is a certificate at the safe end of the bracket.
fn bisect(
    kind: LoopKind,
    scaled: &[DMatrix<f64>],
    mut lo: f64,
    mut hi: f64,
) -> (DMatrix<f64>, usize) {
    let n = scaled[0].nrows();
    let mut best_scaled = DMatrix::<f64>::identity(n, n);
    let mut solves = 0;
    let feasible_at = |rate: f64, solves: &mut usize| -> Option<DMatrix<f64>> {
        let (prob, vars, pv) = problem(kind, scaled, rate);
        *solves += 1;
        let s = prob.solve().ok()?;
        s.solved.then(|| vars.value(pv, &s.x))
    };
    for _ in 0..60 {
        if (hi - lo).abs() <= 1e-7 * hi.abs().max(1e-3) {
            break;
        }
        let mid = 0.5 * (lo + hi);
        match (kind, feasible_at(mid, &mut solves)) {
            (LoopKind::Sampled, Some(p)) => {
                hi = mid;
                best_scaled = p;
            }
            (LoopKind::Sampled, None) => lo = mid,
            (LoopKind::Continuous, Some(p)) => {
                lo = mid;
                best_scaled = p;
            }
            (LoopKind::Continuous, None) => hi = mid,
        }
    }
    (best_scaled, solves)
}

/// The dual certificate that no common P exists at the stability bound, checked against
/// the LMIs' own matrices (Farkas); not valid where the solver gave none.
fn dual_certificate(kind: LoopKind, scaled: &[DMatrix<f64>]) -> FarkasCheck {
    let bound = match kind {
        LoopKind::Sampled => 1.0,
        LoopKind::Continuous => 0.0,
    };
    let (prob, _, _) = problem(kind, scaled, bound);
    match prob.solve() {
        Ok(s) => prob.farkas(&s.duals),
        Err(_) => FarkasCheck {
            relative_residual: f64::NAN,
            objective: f64::NAN,
            min_eigenvalue: f64::NAN,
            valid: false,
        },
    }
}

/// Both certificates for a gain set on the paper's four partitions.
pub fn certify(plant: &PlantParams, gains: &Gains, period_s: f64) -> Certification {
    let names: Vec<Option<Partition>> = Partition::ALL.into_iter().map(Some).collect();
    let cont: Vec<DMatrix<f64>> = Partition::ALL
        .iter()
        .map(|p| lq::continuous_closed_loop(&p.submodel(plant), gains))
        .collect();
    let samp: Vec<DMatrix<f64>> = Partition::ALL
        .iter()
        .map(|p| lq::sampled_closed_loop(&p.submodel(plant), period_s, gains))
        .collect();
    Certification {
        gains: *gains,
        period_s,
        continuous: common_lyapunov(LoopKind::Continuous, &cont, &names),
        sampled: common_lyapunov(LoopKind::Sampled, &samp, &names),
        covers: COVERS,
        does_not_cover: DOES_NOT_COVER,
    }
}

fn render_one(out: &mut String, title: &str, c: &CommonLyapunov) {
    use std::fmt::Write as _;
    let (sym, unit, bound) = match c.kind {
        LoopKind::Continuous => ("alpha", " 1/s", "alpha > 0"),
        LoopKind::Sampled => ("lambda", "", "lambda < 1"),
    };
    let _ = writeln!(out, "{title}");
    let verdict = if c.feasible {
        format!(
            "common quadratic Lyapunov function FOUND: {sym} = {:.6}{unit} ({bound})",
            c.rate
        )
    } else {
        format!(
            "NO common quadratic Lyapunov function: the best {sym} reached is {:.6}{unit} ({bound} needed)",
            c.rate
        )
    };
    let _ = writeln!(out, "  {verdict}");
    let own = match c.kind {
        LoopKind::Continuous => "own -max Re(eig)",
        LoopKind::Sampled => "own spectral radius",
    };
    let _ = writeln!(
        out,
        "  {:<9} {:>20} {:>16} {:>16}",
        "partition",
        own,
        format!("{sym} under P"),
        "LMI min eig"
    );
    for p in &c.partitions {
        let name = p.partition.map_or("-".to_string(), |p| p.to_string());
        let _ = writeln!(
            out,
            "  {name:<9} {:>20.6} {:>16.6} {:>16.3e}",
            p.own_rate, p.rate_under_p, p.lmi_min_eig
        );
    }
    let eigs: Vec<String> = c.p_eigenvalues.iter().map(|e| format!("{e:.4e}")).collect();
    let _ = writeln!(
        out,
        "  P eigenvalues [{}], condition {:.3e} (raw units; {:.3e} in the scaled states)",
        eigs.join(", "),
        c.p_condition,
        c.scaled_p_condition
    );
    if let Some(f) = &c.infeasibility {
        let _ = writeln!(
            out,
            "  dual certificate at the bound: {} (objective {:.3e}, relative residual {:.1e}, min eig {:.1e})",
            if f.valid {
                "valid, no P exists"
            } else {
                "not conclusive"
            },
            f.objective,
            f.relative_residual,
            f.min_eigenvalue
        );
    }
    let _ = writeln!(out, "  ({} SDPs solved)", c.solves);
}

/// The text `design --certify` prints.
pub fn render(c: &Certification) -> String {
    let mut out = format!(
        "Common Lyapunov certificate for K_P = {:.4}, K_V = {:.4}, K_I = {:.4}, K_U = {:.4}\n",
        c.gains.kp, c.gains.kv, c.gains.ki, c.gains.ku
    );
    render_one(
        &mut out,
        "Continuous loop (the paper's, A_i'P + P A_i <= -2 alpha P):",
        &c.continuous,
    );
    render_one(
        &mut out,
        &format!(
            "Sampled loop as it runs ({:.0} us, ZOH, one period of PDO delay; A_i'P A_i <= lambda^2 P):",
            c.period_s * 1e6
        ),
        &c.sampled,
    );
    out.push_str(&format!(
        "Covers: {}.\nDoes not cover: {}.\n",
        c.covers, c.does_not_cover
    ));
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn m2(v: [f64; 4]) -> DMatrix<f64> {
        DMatrix::from_row_slice(2, 2, &v)
    }

    #[test]
    fn a_switched_pair_with_a_known_common_function() {
        // A_1 = [-1 1; 0 -2] and A_2 = [-1 0; 1 -2] share V = x'x... not quite: both
        // have A + A' <= -2 alpha I with alpha = (3 - sqrt 2)/2 for A_1 and A_2 alike.
        let a = [m2([-1.0, 1.0, 0.0, -2.0]), m2([-1.0, 0.0, 1.0, -2.0])];
        let c = common_lyapunov(LoopKind::Continuous, &a, &[None, None]);
        assert!(c.feasible, "{c:?}");
        // P = I gives alpha = (3 - sqrt 2)/2 = 0.79; the best common rate is at least that
        // and at most the slowest own rate (1).
        assert!(
            c.rate >= (3.0 - 2f64.sqrt()) / 2.0 - 1e-6 && c.rate <= 1.0 + 1e-9,
            "{}",
            c.rate
        );
        // Checked independently: V decreases at the reported rate in both.
        let p = DMatrix::from_fn(2, 2, |i, j| c.p[i][j]);
        for m in &a {
            let lmi = -(m.transpose() * &p + &p * m) - &p * (2.0 * c.rate * (1.0 - 1e-6));
            assert!(lmi.symmetric_eigenvalues().min() > -1e-9);
        }
    }

    #[test]
    fn two_stable_systems_whose_switching_is_unstable_have_no_common_function() {
        // Each is stable (eigenvalues -0.1 +- i sqrt(10)... ), yet switching between them
        // at the right moments diverges: no common quadratic V exists.
        let a = [m2([-0.1, 1.0, -10.0, -0.1]), m2([-0.1, 10.0, -1.0, -0.1])];
        for m in &a {
            assert!(own_rate(LoopKind::Continuous, m) > 0.0);
        }
        let c = common_lyapunov(LoopKind::Continuous, &a, &[None, None]);
        assert!(!c.feasible, "{c:?}");
        assert!(c.rate < 0.0);
        let f = c.infeasibility.as_ref().expect("a certificate");
        assert!(f.valid, "{f:?}");
    }

    #[test]
    fn a_sampled_certificate_checked_by_an_independent_eigenvalue_test() {
        // A scaled rotation with a shear, in badly scaled units: rho < ||A||.
        let t = 0.3f64;
        let (c, s) = (t.cos(), t.sin());
        let a1 = m2([0.9 * c, -0.9 * s * 1e3, 0.9 * s * 1e-3, 0.9 * c]);
        let a2 = m2([0.8, 0.05 * 1e3, 0.0, 0.85]);
        let cert = common_lyapunov(LoopKind::Sampled, &[a1.clone(), a2.clone()], &[None, None]);
        assert!(cert.feasible, "{cert:?}");
        assert!(cert.rate >= cert.slowest_own_rate - 1e-9);
        let p = DMatrix::from_fn(2, 2, |i, j| cert.p[i][j]);
        // Independent of the Cholesky check: the generalised eigenvalues of (A'PA, P), i.e.
        // the eigenvalues of P^-1 A'PA, are at most lambda^2.
        let p_inv = p.clone().try_inverse().expect("P invertible");
        for a in [&a1, &a2] {
            let m = &p_inv * a.transpose() * &p * a;
            let top = m
                .complex_eigenvalues()
                .iter()
                .map(|z| z.re)
                .fold(f64::MIN, f64::max);
            assert!(
                top <= cert.rate * cert.rate * (1.0 + 1e-6),
                "{top} vs {}",
                cert.rate
            );
        }
        // And the raw P is badly conditioned, the scaled one is not.
        assert!(cert.scaled_p_condition < cert.p_condition);
    }

    #[test]
    fn experiment_2_sampled_at_1_khz_has_no_common_function() {
        // Experiment 2's continuous design is unstable sampled at 1 kHz in both backlash
        // partitions: no common P for the sampled loop can exist, and the certificate says
        // so with a dual certificate.
        let plant = PlantParams::paper();
        let d = crate::design_continuous(
            &plant,
            Partition::ContactLow,
            &crate::Weights::paper(),
            1e-3,
        )
        .expect("design");
        let c = certify(&plant, &d.gains, 1e-3);
        assert!(!c.sampled.feasible);
        assert!(c.sampled.slowest_own_rate > 1.0);
        assert!(
            c.sampled.infeasibility.as_ref().is_some_and(|f| f.valid),
            "{:?}",
            c.sampled.infeasibility
        );
        assert_eq!(c.sampled.partitions.len(), 4);
        assert_eq!(c.sampled.partitions[0].closed_loop.len(), 4);
    }
}
