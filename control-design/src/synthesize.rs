//! `design --synthesize`: gains that come with a proof. Quadratic stabilisation of the
//! switched, sampled, delayed loop by LMIs: one state feedback K = Y X^-1 and one
//! Lyapunov function V = z' gamma X^-1 z for all four partitions at once, with a
//! guaranteed cost and a torque bound.
//!
//! State z = (q_M, qdot_M, q_I, tau_{k-1}) of [`super::lq::delayed_model`], input tau_k =
//! -K z. For every partition i (minimise gamma over X > 0, Y, gamma):
//!
//! ```text
//! [ X            (A_i X - B Y)'   X Q^1/2   Y' r^1/2 ]
//! [ A_i X - B Y   X               0         0        ]  >= 0
//! [ Q^1/2 X       0               gamma I   0        ]
//! [ r^1/2 Y       0               0         gamma    ]
//! ```
//!
//! gives V(z+) - V(z) <= -(z'Qz + r tau^2) in every partition (Schur complement, then the
//! congruence diag(X^-1, I, ...)), so under arbitrary switching the loop is stable and
//! sum_k (z'Qz + r tau^2) <= V(z_0) <= gamma once `[1 z_0'; z_0 X] >= 0` puts the step's
//! initial state z_0 = (-step, 0, 0, 0) inside {z' X^-1 z <= 1}. `[u_max^2 Y; Y' X] >= 0`
//! bounds |K z| by u_max on that ellipsoid, which V keeps invariant: the command the step
//! asks for never exceeds the drive's max torque while the linear models hold. The cost
//! is the config's Q and r times the period per sample (the rectangle rule of the
//! continuous cost integral, so the bound reads as that integral and does not grow with
//! the rate; it also keeps gamma near the LMIs' other entries).
//!
//! The result is certified afresh by [`super::certify`]; where no gain exists at the
//! requested period, the longest period at which one does is searched down to the
//! shortest cycle the bus carries.

use nalgebra::{DMatrix, DVector};
use plant_model::{Partition, PlantParams};
use serde::Serialize;

use super::certify::{self, Certification};
use super::lmi::{Affine, FarkasCheck, Problem, Vars};
use super::lq::{self, Gains, Weights};

/// What to synthesise for.
#[derive(Clone, Debug)]
pub struct Request {
    /// Cycle period \[s\].
    pub period_s: f64,
    /// The cost weights (Q on q_M, qdot_M, q_I; r on the torque).
    pub weights: Weights,
    /// The torque the drive clamps at \[Nm\].
    pub max_torque_nm: f64,
    /// The position step the cost and torque bounds are for \[rad\].
    pub step_rad: f64,
    /// The shortest cycle period to search down to \[s\] (the bus's limit).
    pub shortest_period_s: f64,
}

/// One period tried: is the switched loop quadratically stabilisable there at all?
#[derive(Clone, Debug, Serialize)]
pub struct Attempt {
    /// Cycle period \[s\].
    pub period_s: f64,
    /// Clarabel's status.
    pub status: String,
    /// Some K has a common quadratic Lyapunov function at this period.
    pub feasible: bool,
}

/// The answer of `design --synthesize`.
#[derive(Clone, Debug, Serialize)]
pub struct Synthesis {
    /// The period asked for \[s\].
    pub requested_period_s: f64,
    /// At the requested period, when no gain has a common quadratic Lyapunov function
    /// there: the solver's dual certificate of that, checked against the LMIs.
    pub infeasibility: Option<FarkasCheck>,
    /// The period the gains are for \[s\]: the requested one, or the longest (whole
    /// microseconds) below it at which gains exist; `None`: none down to the bus's limit.
    pub period_s: Option<f64>,
    /// Every period tried for stabilisability.
    pub attempts: Vec<Attempt>,
    /// The gains (rounded to six significant digits; certified as rounded).
    pub gains: Option<Gains>,
    /// Guaranteed cost of the step: sum over samples of T (z'Qz + r tau^2) is at most this
    /// in every partition under any switching (the continuous cost integral by the
    /// rectangle rule).
    pub cost_bound: Option<f64>,
    /// The discrete LQ design's own cost for the step in CM-low alone (one partition's
    /// optimum: no bound that holds for all four is below it).
    pub lq_cost_contact_low: Option<f64>,
    /// The drive's max torque \[Nm\].
    pub max_torque_nm: f64,
    /// The step \[rad\].
    pub step_rad: f64,
    /// The torque LMI (|tau| <= the drive's max over the whole response) was met; false:
    /// no gain meets it with a common Lyapunov function, and the gains are synthesised
    /// without it.
    pub torque_lmi_met: bool,
    /// Where the torque LMI was not met: the solver's status for the problem with it, and
    /// its dual certificate when it returned one (checked).
    pub torque_lmi_status: Option<String>,
    /// That certificate.
    pub torque_infeasibility: Option<FarkasCheck>,
    /// |tau| in the first cycle of the step, |K_P| times the step \[Nm\].
    pub first_torque_nm: Option<f64>,
    /// The bound on |tau| over the whole response that V proves for these gains:
    /// sqrt(z0'P z0 K P^-1 K') with P = X^-1 \[Nm\].
    pub proven_torque_bound_nm: Option<f64>,
    /// The largest step whose proven torque bound stays within the drive's max \[rad\].
    pub largest_step_within_torque_rad: Option<f64>,
    /// Smallest eigenvalue of each LMI at the solution over its largest |eigenvalue|
    /// (scaled states), checked outside the solver: per partition, then the torque (if
    /// used) and the initial-state LMI.
    pub lmi_relative_min_eigs: Vec<f64>,
    /// The certificate of the synthesised gains (`design --certify`).
    pub certification: Option<Certification>,
}

/// Symmetric square root.
fn sqrtm(m: &DMatrix<f64>) -> DMatrix<f64> {
    let e = ((m + m.transpose()) * 0.5).symmetric_eigen();
    let s = DMatrix::from_diagonal(&e.eigenvalues.map(|x| x.max(0.0).sqrt()));
    &e.eigenvectors * s * e.eigenvectors.transpose()
}

/// The sampled, delayed plant at `period_s` in scaled states: the balanced closed loops of
/// the discrete LQ design (CM-low) give the scaling D (z = D z_scaled), or the open loops
/// if that design fails. Returns D and the per-partition (A, B), scaled.
struct Scaled {
    d: DVector<f64>,
    models: Vec<(DMatrix<f64>, DMatrix<f64>)>,
}

fn scaled(plant: &PlantParams, weights: &Weights, period_s: f64) -> Scaled {
    let mats: Vec<DMatrix<f64>> =
        match lq::design_discrete(plant, Partition::ContactLow, weights, period_s) {
            Ok(d) => Partition::ALL
                .iter()
                .map(|p| lq::sampled_closed_loop(&p.submodel(plant), period_s, &d.gains))
                .collect(),
            Err(_) => Partition::ALL
                .iter()
                .map(|p| lq::delayed_model(&p.submodel(plant), period_s).0)
                .collect(),
        };
    let d = certify::balance(&mats);
    let dm = DMatrix::from_diagonal(&d);
    let dinv = DMatrix::from_diagonal(&d.map(|x| 1.0 / x));
    let models = Partition::ALL
        .iter()
        .map(|p| {
            let (a, b) = lq::delayed_model(&p.submodel(plant), period_s);
            (&dinv * a * &dm, &dinv * b)
        })
        .collect();
    Scaled { d, models }
}

/// The slowest common decay rate that counts as stabilised [1/s]: V = z'Pz falls at
/// least as exp(-2 sigma t) under any switching (sigma = 0.1: a time constant of 10 s).
pub const MIN_DECAY_PER_S: f64 = 0.1;

/// Is the switched loop quadratically stabilisable at this period at all: some K and a
/// common P with every partition's V decreasing (any cost, any torque)? X >= I, X <= t I
/// and `[lambda^2 X (A_i X - B Y)'; (A_i X - B Y) X] >= 0` with lambda = exp(-sigma T),
/// sigma = [`MIN_DECAY_PER_S`]: a decrease that is strict by more than a config's
/// six-digit gains can lose.
///
/// Returns the attempt, the dual certificate where there is none, and the gain found where
/// there is one.
pub fn stabilisable(
    plant: &PlantParams,
    weights: &Weights,
    period_s: f64,
) -> (Attempt, Option<FarkasCheck>, Option<Gains>) {
    let sc = scaled(plant, weights, period_s);
    let n = 4;
    let mut v = Vars::default();
    let xv = v.sym(n);
    let yv = v.full(1, n);
    let tv = v.full(1, 1);
    let nv = v.count();
    let (x, y, t) = (v.expr(xv), v.expr(yv), v.expr(tv));
    let lam2 = (-2.0 * MIN_DECAY_PER_S * period_s).exp();
    let mut lmis = vec![
        x.sub(&Affine::constant(DMatrix::identity(n, n), nv)),
        t.times_identity(n).sub(&x),
    ];
    for (a, b) in &sc.models {
        let acl = x.left(a).sub(&y.left(b));
        lmis.push(Affine::blocks(&[
            vec![x.scale(lam2), acl.t()],
            vec![acl, x.clone()],
        ]));
    }
    let mut c = vec![0.0; nv];
    c[nv - 1] = 1.0;
    let prob = Problem { c, lmis };
    match prob.solve() {
        Ok(s) => {
            let farkas = s.infeasible.then(|| prob.farkas(&s.duals));
            let gains = s
                .solved
                .then(|| {
                    let x_inv = v.value(xv, &s.x).try_inverse()?;
                    let dinv = DMatrix::from_diagonal(&sc.d.map(|x| 1.0 / x));
                    Some(gains_of(&(v.value(yv, &s.x) * x_inv * dinv)))
                })
                .flatten();
            (
                Attempt {
                    period_s,
                    status: s.status,
                    feasible: s.solved,
                },
                farkas,
                gains,
            )
        }
        Err(status) => (
            Attempt {
                period_s,
                status,
                feasible: false,
            },
            None,
            None,
        ),
    }
}

/// K as gains, rounded to six significant digits as a config holds them: what is
/// certified is what is run.
fn gains_of(k: &DMatrix<f64>) -> Gains {
    Gains {
        kp: round6(k[(0, 0)]),
        kv: round6(k[(0, 1)]),
        ki: round6(k[(0, 2)]),
        ku: round6(k[(0, 3)]),
    }
}

struct Solved {
    gains: Gains,
    gamma: f64,
    proven_torque_per_step: f64,
    lmi_relative_min_eigs: Vec<f64>,
}

/// The step's cost under the discrete LQ design of CM-low alone, sum T (z'Qz + r tau^2)
/// (the DARE runs on the weights per sample: times T, the same cost as the bound's).
fn lq_step_cost(plant: &PlantParams, req: &Request, period_s: f64) -> Option<f64> {
    let d = lq::design_discrete(plant, Partition::ContactLow, &req.weights, period_s).ok()?;
    Some(d.riccati.p[(0, 0)] * req.step_rad * req.step_rad * period_s)
}

/// The guaranteed-cost synthesis at one period, with or without the torque LMI.
fn guaranteed_cost(
    plant: &PlantParams,
    req: &Request,
    period_s: f64,
    torque: bool,
) -> Result<Solved, (String, Option<FarkasCheck>)> {
    let sc = scaled(plant, &req.weights, period_s);
    let n = 4;
    let dm = DMatrix::from_diagonal(&sc.d);
    let dinv = DMatrix::from_diagonal(&sc.d.map(|x| 1.0 / x));
    // The cost normalised by the LQ design's own (so gamma is near 1 and the LMIs' entries
    // are of one size), and per sample times T.
    let norm = lq_step_cost(plant, req, period_s)
        .filter(|c| c.is_finite() && *c > 0.0)
        .unwrap_or(1.0);
    let mut v = Vars::default();
    let xv = v.sym(n);
    let yv = v.full(1, n);
    let gv = v.full(1, 1);
    let nv = v.count();
    let (x, y, g) = (v.expr(xv), v.expr(yv), v.expr(gv));
    let mut q = DMatrix::<f64>::zeros(n, n);
    for i in 0..3 {
        for j in 0..3 {
            q[(i, j)] = req.weights.q[i][j] * period_s / norm;
        }
    }
    let qh = sqrtm(&(&dm * q * &dm));
    let rh = (req.weights.r * period_s / norm).sqrt();
    let z0 = &dinv * DVector::from_column_slice(&[-req.step_rad, 0.0, 0.0, 0.0]);
    let z0 = DMatrix::from_column_slice(n, 1, z0.as_slice());
    let zero = |r, c| Affine::zeros(r, c, nv);
    let konst = |m: DMatrix<f64>| Affine::constant(m, nv);
    let mut lmis = vec![];
    for (a, b) in &sc.models {
        let acl = x.left(a).sub(&y.left(b));
        lmis.push(Affine::blocks(&[
            vec![x.clone(), acl.t(), x.right(&qh), y.t().scale(rh)],
            vec![acl.clone(), x.clone(), zero(n, n), zero(n, 1)],
            vec![x.left(&qh), zero(n, n), g.times_identity(n), zero(n, 1)],
            vec![y.scale(rh), zero(1, n), zero(1, n), g.clone()],
        ]));
    }
    if torque {
        let u2 = req.max_torque_nm * req.max_torque_nm;
        lmis.push(Affine::blocks(&[
            vec![konst(DMatrix::from_element(1, 1, u2)), y.clone()],
            vec![y.t(), x.clone()],
        ]));
    }
    lmis.push(Affine::blocks(&[
        vec![
            konst(DMatrix::from_element(1, 1, 1.0)),
            konst(z0.transpose()),
        ],
        vec![konst(z0.clone()), x.clone()],
    ]));
    let mut c = vec![0.0; nv];
    c[nv - 1] = 1.0;
    let prob = Problem { c, lmis };
    let s = prob.solve().map_err(|e| (e, None))?;
    if !s.solved {
        let farkas = s.infeasible.then(|| prob.farkas(&s.duals));
        return Err((s.status, farkas));
    }
    let xs = v.value(xv, &s.x);
    let ys = v.value(yv, &s.x);
    let gamma = v.value(gv, &s.x)[(0, 0)] * norm;
    let x_inv = xs
        .clone()
        .try_inverse()
        .ok_or_else(|| ("X is singular".to_string(), None))?;
    let k = &ys * &x_inv * &dinv;
    let gains = gains_of(&k);
    // max |K z| over {z' X^-1 z <= z0' X^-1 z0}, per unit of step (scaled states; K D is
    // the scaled gain).
    let ks = &ys * &x_inv;
    let level = (z0.transpose() * &x_inv * &z0)[(0, 0)];
    let reach = (&ks * &xs * ks.transpose())[(0, 0)];
    let proven_torque_per_step = (level * reach).sqrt() / req.step_rad;
    let lmi_relative_min_eigs = (0..prob.lmis.len())
        .map(|i| {
            let m = prob.value(i, &s.x);
            let e = ((&m + m.transpose()) * 0.5).symmetric_eigenvalues();
            e.min() / e.amax().max(1e-300)
        })
        .collect();
    Ok(Solved {
        gains,
        gamma,
        proven_torque_per_step,
        lmi_relative_min_eigs,
    })
}

/// Synthesises gains at the requested period, or at the longest period below it (down to
/// the bus's limit) at which gains with a common Lyapunov function exist.
pub fn synthesize(plant: &PlantParams, req: &Request) -> Synthesis {
    let mut attempts = vec![];
    let (a, infeasibility, first) = stabilisable(plant, &req.weights, req.period_s);
    let mut period = a.feasible.then_some(req.period_s);
    let mut stabilising = first;
    attempts.push(a);
    if period.is_none() && req.shortest_period_s < req.period_s {
        let (a, _, _) = stabilisable(plant, &req.weights, req.shortest_period_s);
        let ok = a.feasible;
        attempts.push(a);
        if ok {
            // Bisect to 1 us between the feasible shortest and the infeasible requested,
            // then the whole microsecond below the boundary (the unit of cycle.period_us).
            let (mut lo, mut hi) = (req.shortest_period_s, req.period_s);
            while hi - lo > 1e-6 {
                let mid = 0.5 * (lo + hi);
                let (a, _, _) = stabilisable(plant, &req.weights, mid);
                let ok = a.feasible;
                attempts.push(a);
                if ok { lo = mid } else { hi = mid }
            }
            let mut us = (lo * 1e6).floor();
            while us * 1e-6 >= req.shortest_period_s {
                let (a, _, g) = stabilisable(plant, &req.weights, us * 1e-6);
                let ok = a.feasible;
                attempts.push(a);
                if ok {
                    period = Some(us * 1e-6);
                    stabilising = g;
                    break;
                }
                us -= 1.0;
            }
        }
    }
    let mut torque_failure = None;
    let (solved, torque_lmi_met) = match period {
        Some(t) => match guaranteed_cost(plant, req, t, true) {
            Ok(s) => (Some(s), true),
            Err(why) => {
                torque_failure = Some(why);
                (guaranteed_cost(plant, req, t, false).ok(), false)
            }
        },
        None => (None, false),
    };
    let (torque_lmi_status, torque_infeasibility) = match torque_failure {
        Some((status, farkas)) => (Some(status), farkas),
        None => (None, None),
    };
    // Where the guaranteed-cost problem fails (at the very edge of stabilisability), the
    // stabilising gain stands alone: a common Lyapunov function, no cost bound.
    let gains = solved
        .as_ref()
        .map(|s| s.gains)
        .or(stabilising.filter(|_| period.is_some()));
    let lq_cost_contact_low = period.and_then(|t| lq_step_cost(plant, req, t));
    let certification = gains
        .zip(period)
        .map(|(g, t)| certify::certify(plant, &g, t));
    Synthesis {
        requested_period_s: req.period_s,
        infeasibility,
        period_s: period,
        attempts,
        gains,
        cost_bound: solved.as_ref().map(|s| s.gamma),
        lq_cost_contact_low,
        max_torque_nm: req.max_torque_nm,
        step_rad: req.step_rad,
        torque_lmi_met,
        torque_lmi_status,
        torque_infeasibility,
        first_torque_nm: gains.map(|g| g.kp.abs() * req.step_rad),
        proven_torque_bound_nm: solved
            .as_ref()
            .map(|s| s.proven_torque_per_step * req.step_rad),
        largest_step_within_torque_rad: solved
            .as_ref()
            .map(|s| req.max_torque_nm / s.proven_torque_per_step),
        lmi_relative_min_eigs: solved.map(|s| s.lmi_relative_min_eigs).unwrap_or_default(),
        certification,
    }
}

/// The config `--write-config` writes: `source` (a config's TOML) with the synthesised
/// gains in `[controller]` (its weights kept, its design dropped) and the period in
/// `[cycle]`, under a comment that says where it came from and what is proven.
pub fn config_text(source: &str, source_name: &str, s: &Synthesis) -> Result<String, String> {
    let (Some(g), Some(t)) = (s.gains, s.period_s) else {
        return Err("no gains were synthesised".into());
    };
    let mut table: toml::Table = source
        .parse()
        .map_err(|e| format!("{source_name} is not TOML: {e}"))?;
    let mut controller = toml::Table::new();
    if let Some(toml::Value::Table(old)) = table.get("controller") {
        for key in ["q", "r"] {
            if let Some(v) = old.get(key) {
                controller.insert(key.into(), v.clone());
            }
        }
    }
    let mut gains = toml::Table::new();
    for (k, v) in [("kp", g.kp), ("kv", g.kv), ("ki", g.ki), ("ku", g.ku)] {
        gains.insert(k.into(), toml::Value::Float(v));
    }
    controller.insert("gains".into(), toml::Value::Table(gains));
    table.insert("controller".into(), toml::Value::Table(controller));
    let cycle = table
        .entry("cycle")
        .or_insert_with(|| toml::Value::Table(toml::Table::new()));
    if let toml::Value::Table(c) = cycle {
        c.insert(
            "period_us".into(),
            toml::Value::Integer((t * 1e6).round() as i64),
        );
    }
    let body = toml::to_string(&table).map_err(|e| format!("writing the config: {e}"))?;
    let cert = s.certification.as_ref();
    let lambda = cert.map_or(f64::NAN, |c| c.sampled.rate);
    let alpha = cert.map_or(f64::NAN, |c| c.continuous.rate);
    let mut head = vec![
        format!(
            "Synthesised by `hil-daemon design --config {source_name} --synthesize` at {:.0} us:",
            t * 1e6
        ),
        "gains with one quadratic Lyapunov function for all four partitions of the sampled loop"
            .into(),
        format!(
            "with the one-period PDO delay: lambda = {lambda:.6} < 1 under arbitrary switching"
        ),
        format!("(the continuous loop's common rate: alpha = {alpha:.4} 1/s)."),
    ];
    if let Some(cost) = s.cost_bound {
        head.push(format!(
            "Guaranteed cost of a {} rad step: sum T (z'Qz + r tau^2) <= {cost:.4}, with the weights below.",
            s.step_rad
        ));
    }
    if let Some(bound) = s.proven_torque_bound_nm {
        head.push(format!(
            "Proven |tau| over the step's response: at most {bound:.1} Nm ({}).",
            if s.torque_lmi_met {
                format!("within the drive's {} Nm", s.max_torque_nm)
            } else {
                format!(
                    "the drive clamps at {} Nm, steps above {:.4} rad may reach the clamp",
                    s.max_torque_nm,
                    s.largest_step_within_torque_rad.unwrap_or(f64::NAN)
                )
            }
        ));
    }
    head.push(format!("Covers {}.", certify::COVERS));
    head.push(format!("Not: {}.", certify::DOES_NOT_COVER));
    head.push("Checked by `hil-daemon design --config <this file> --certify`.".into());
    let head: String = head.iter().map(|l| format!("# {l}\n")).collect();
    Ok(format!("{head}\n{body}"))
}

fn round6(v: f64) -> f64 {
    if v == 0.0 || !v.is_finite() {
        return v;
    }
    let digits = 6 - 1 - v.abs().log10().floor() as i32;
    let f = 10f64.powi(digits);
    (v * f).round() / f
}

/// The text `design --synthesize` prints.
pub fn render(s: &Synthesis) -> String {
    use std::fmt::Write as _;
    let mut out = String::new();
    let req_us = s.requested_period_s * 1e6;
    if let Some(f) = &s.infeasibility {
        let _ = writeln!(
            out,
            "No gain on (q_M, qdot_M, q_I, tau_k-1) has a common quadratic Lyapunov function for the four partitions at {req_us:.0} us with the one-period PDO delay: the solver's dual certificate is {} (objective {:.3e}, relative residual {:.1e}, min eig {:.1e}).",
            if f.valid { "valid" } else { "NOT conclusive" },
            f.objective,
            f.relative_residual,
            f.min_eigenvalue
        );
    }
    let tried: Vec<String> = s
        .attempts
        .iter()
        .map(|a| {
            format!(
                "{:.1} {}",
                a.period_s * 1e6,
                if a.feasible { "yes" } else { "no" }
            )
        })
        .collect();
    let _ = writeln!(
        out,
        "Quadratically stabilisable at [us]: {}",
        tried.join(", ")
    );
    let (Some(t), Some(g)) = (s.period_s, s.gains) else {
        let _ = writeln!(
            out,
            "No gain exists at {req_us:.0} us nor at any period down to the bus's shortest cycle."
        );
        return out;
    };
    if (t - s.requested_period_s).abs() > 1e-12 {
        let _ = writeln!(
            out,
            "The longest period at which gains exist: {:.0} us ({:.0} Hz).",
            t * 1e6,
            1.0 / t
        );
    }
    let _ = writeln!(
        out,
        "Synthesised at {:.0} us: K_P = {}, K_V = {}, K_I = {}, K_U = {}",
        t * 1e6,
        g.kp,
        g.kv,
        g.ki,
        g.ku
    );
    if s.cost_bound.is_none() {
        let _ = writeln!(
            out,
            "  no guaranteed cost or torque bound: at this edge of stabilisability the guaranteed-cost LMIs are not solved, and the gain is the stabilising one alone"
        );
    } else {
        let _ = writeln!(
            out,
            "  guaranteed cost of a {} rad step: sum T (z'Qz + r tau^2) <= {:.4} in every partition under any switching (the discrete LQ design's own, CM-low alone: {:.4})",
            s.step_rad,
            s.cost_bound.unwrap_or(f64::NAN),
            s.lq_cost_contact_low.unwrap_or(f64::NAN)
        );
        let _ = writeln!(
            out,
            "  torque: {:.3} Nm in the first cycle; over the whole response at most {:.3} Nm (proven), the drive's max {:.3} Nm: {}",
            s.first_torque_nm.unwrap_or(f64::NAN),
            s.proven_torque_bound_nm.unwrap_or(f64::NAN),
            s.max_torque_nm,
            if s.torque_lmi_met {
                "the torque LMI holds".to_string()
            } else {
                format!(
                    "the solver finds no gain that meets the torque LMI with a common Lyapunov function ({}{}); synthesised without it, the proven bound stays within the clamp for steps up to {:.4} rad",
                    s.torque_lmi_status.as_deref().unwrap_or("-"),
                    s.torque_infeasibility
                        .as_ref()
                        .map_or(String::new(), |f| format!(
                            ", dual certificate {}",
                            if f.valid { "valid" } else { "not conclusive" }
                        )),
                    s.largest_step_within_torque_rad.unwrap_or(f64::NAN)
                )
            }
        );
        let eigs: Vec<String> = s
            .lmi_relative_min_eigs
            .iter()
            .map(|e| format!("{e:.1e}"))
            .collect();
        let _ = writeln!(
            out,
            "  LMIs at the solution, smallest over largest |eigenvalue| (4 partitions, {}step): {}",
            if s.torque_lmi_met { "torque, " } else { "" },
            eigs.join(", ")
        );
    }
    if let Some(c) = &s.certification {
        out.push_str(&certify::render(c));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn request(period_s: f64) -> Request {
        Request {
            period_s,
            weights: Weights::paper(),
            max_torque_nm: 30.0,
            step_rad: 1.0,
            shortest_period_s: 380e-6,
        }
    }

    #[test]
    fn at_1_khz_no_gain_exists_and_the_longest_period_is_found() {
        let plant = PlantParams::paper();
        let s = synthesize(&plant, &request(1e-3));
        eprintln!("{}", render(&s));
        let f = s
            .infeasibility
            .as_ref()
            .expect("a dual certificate at 1 ms");
        assert!(f.valid, "{f:?}");
        let t = s.period_s.expect("a period above the bus's limit");
        assert!((380e-6..1e-3).contains(&t), "{t}");
        // The boundary is where stabilisability changes: feasible at t, not 2 us above.
        assert!(stabilisable(&plant, &Weights::paper(), t).0.feasible);
        let g = s.gains.expect("gains at the longest period");
        assert!(
            s.certification.as_ref().is_some_and(|c| c.sampled.feasible),
            "{g:?}"
        );
        assert!(!stabilisable(&plant, &Weights::paper(), t + 2e-6).0.feasible);
    }

    #[test]
    fn synthesised_gains_at_2_khz_are_certified_and_bounded() {
        let plant = PlantParams::paper();
        let s = synthesize(&plant, &request(500e-6));
        eprintln!("{}", render(&s));
        assert!(s.infeasibility.is_none());
        assert_eq!(s.period_s, Some(500e-6));
        let g = s.gains.expect("gains at 2 kHz");
        let c = s.certification.as_ref().expect("certified");
        assert!(c.sampled.feasible, "{:?}", c.sampled);
        for p in Partition::ALL {
            let a = lq::sampled_closed_loop(&p.submodel(&plant), 500e-6, &g);
            assert!(crate::riccati::spectral_radius(&a) < 1.0, "{p}");
        }
        // Each LMI holds at the solution to the solver's accuracy.
        assert!(
            s.lmi_relative_min_eigs.iter().all(|&e| e > -1e-6),
            "{:?}",
            s.lmi_relative_min_eigs
        );
        // No bound over four partitions beats one partition's own optimum.
        assert!(s.cost_bound.expect("bound") >= s.lq_cost_contact_low.expect("lq") * (1.0 - 1e-6));
        // The proven torque bound is consistent with the first cycle's torque, and with the
        // drive's limit where the torque LMI was met.
        let bound = s.proven_torque_bound_nm.expect("bound");
        assert!(s.first_torque_nm.expect("first") <= bound * (1.0 + 1e-6));
        if s.torque_lmi_met {
            assert!(bound <= 30.0 * (1.0 + 1e-6));
        }
    }

    #[test]
    fn the_written_config_loads_and_carries_the_gains() {
        let plant = PlantParams::paper();
        let s = synthesize(&plant, &request(500e-6));
        let src = "[cycle]\nperiod_us = 1000\n[controller]\ndesign = \"CM-low\"\nq = [100.0, 2.5, 100.0]\nr = 1.0\n[run]\nduration_s = 2.0\n";
        let text = config_text(src, "x.toml", &s).expect("text");
        // The config's own loader reads it too: the design CLI test (`design_cli.rs`).
        let cfg: toml::Table = text.parse().expect("TOML");
        assert_eq!(cfg["cycle"]["period_us"].as_integer(), Some(500));
        let g = s.gains.expect("gains");
        let gains = &cfg["controller"]["gains"];
        assert_eq!(gains["kp"].as_float(), Some(g.kp));
        assert_eq!(gains["ki"].as_float(), Some(g.ki));
        assert!(cfg["controller"].get("design").is_none());
        assert_eq!(cfg["run"]["duration_s"].as_float(), Some(2.0));
        assert!(text.starts_with("# Synthesised by"));
    }
}
