//! The stability report of a gain set across the four partitions.
//!
//! Per partition i, with the design's P:
//! 1. the paper's condition (26) as printed;
//! 2. the exact condition for this closed loop: for a continuous design the smallest
//!    eigenvalue of -(A_cl,i' P + P A_cl,i), A_cl,i = A_i - B_i K (what eq. 24 should
//!    give: the printed (24)-(26) carry (dB^2 - 1) where the closed loop has (2 dB - 1),
//!    because K was designed with the nominal B); for a discrete design the smallest
//!    eigenvalue of P - A_cl,i' P A_cl,i of the sampled delayed loop;
//! 3. the continuous closed-loop eigenvalues;
//! 4. the loop as it runs: ZOH at the cycle period with the one-period PDO delay, its
//!    spectral radius, stable if below 1.

use nalgebra::DMatrix;
use plant_model::{LinearisedFriction, Partition, PlantParams};
use serde::Serialize;

use super::lq::{self, Design, DesignKind, Gains, Weights};
use super::riccati::{min_sym_eig, spectral_radius};

/// One row of the report.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct StabilityRow {
    /// The partition.
    pub partition: Partition,
    /// Smallest eigenvalue of the matrix of (26) as printed (continuous designs only).
    pub paper_26_min_eig: Option<f64>,
    /// (26) holds: that matrix is positive definite.
    pub paper_26_holds: Option<bool>,
    /// Smallest eigenvalue of the exact Lyapunov-decrease matrix.
    pub lyapunov_min_eig: Option<f64>,
    /// V = x'Px strictly decreases in this partition.
    pub lyapunov_holds: Option<bool>,
    /// (26) and the exact condition give different verdicts.
    pub disagrees_with_paper_26: Option<bool>,
    /// Continuous closed-loop eigenvalues `[re, im]`.
    pub continuous_eigenvalues: Vec<[f64; 2]>,
    /// All continuous eigenvalues in the open left half plane.
    pub continuous_stable: bool,
    /// Eigenvalues of the sampled delayed closed loop `[re, im]`.
    pub discrete_eigenvalues: Vec<[f64; 2]>,
    /// Their largest modulus.
    pub discrete_spectral_radius: f64,
    /// Spectral radius below 1.
    pub discrete_stable: bool,
}

/// The whole report, as `hil-daemon design --json` prints it.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Report {
    /// The partition designed for (`None` for explicit gains).
    pub partition: Option<Partition>,
    /// Continuous, discrete, or `None` for explicit gains.
    pub kind: Option<DesignKind>,
    /// Cycle period \[s\].
    pub period_s: f64,
    /// Weights (designs only).
    pub weights: Option<Weights>,
    /// The gains analysed.
    pub gains: Gains,
    /// The design's Riccati solution P (row-major).
    #[serde(rename = "P")]
    pub p: Option<Vec<Vec<f64>>>,
    /// Its relative residual.
    pub riccati_relative_residual: Option<f64>,
    /// The linearised friction, eqs. (5)-(9).
    pub friction: LinearisedFriction,
    /// One row per partition, in the paper's order.
    pub stability: Vec<StabilityRow>,
}

fn eig_pairs(m: &DMatrix<f64>) -> Vec<[f64; 2]> {
    let mut v: Vec<[f64; 2]> = m
        .complex_eigenvalues()
        .iter()
        .map(|c| [c.re, c.im])
        .collect();
    v.sort_by(|a, b| a[0].total_cmp(&b[0]).then(b[1].total_cmp(&a[1])));
    v
}

/// Rows 3 and 4, which need only the gains.
fn dynamic_rows(
    plant: &PlantParams,
    gains: &Gains,
    period_s: f64,
    partition: Partition,
) -> StabilityRow {
    let s = partition.submodel(plant);
    let cont = lq::continuous_closed_loop(&s, gains);
    let continuous_eigenvalues = eig_pairs(&cont);
    let disc = lq::sampled_closed_loop(&s, period_s, gains);
    let rho = spectral_radius(&disc);
    StabilityRow {
        partition,
        paper_26_min_eig: None,
        paper_26_holds: None,
        lyapunov_min_eig: None,
        lyapunov_holds: None,
        disagrees_with_paper_26: None,
        continuous_stable: continuous_eigenvalues.iter().all(|e| e[0] < 0.0),
        continuous_eigenvalues,
        discrete_eigenvalues: eig_pairs(&disc),
        discrete_spectral_radius: rho,
        discrete_stable: rho < 1.0,
    }
}

/// The paper's (26) as printed, for a continuous design evaluated in partition `i`.
fn paper_26(plant: &PlantParams, d: &Design, i: Partition) -> f64 {
    let sd = d.partition.submodel(plant);
    let si = i.submodel(plant);
    let p = &d.riccati.p;
    let (_, b) = lq::continuous_model(&sd);
    // dB = Delta(1/J) = (1/J_i) / (1/J_d); db = b_i - b_d; (21): dA = c I2.
    let db_inv_j = sd.j / si.j;
    let delta_b = si.b - sd.b;
    let c = ((1.0 - db_inv_j) * sd.b - db_inv_j * delta_b) / sd.j;
    let mut i2 = DMatrix::<f64>::zeros(3, 3);
    i2[(1, 1)] = 1.0;
    let q = DMatrix::from_fn(3, 3, |r, k| d.weights.q[r][k]);
    let pbbp = p * &b * b.transpose() * p;
    let m = (&i2 * p + p * &i2) * (-c) + pbbp * ((db_inv_j * db_inv_j - 1.0) / d.weights.r) + q;
    min_sym_eig(&m)
}

/// The exact Lyapunov decrease of the design's V = x'Px in partition `i`.
fn exact_lyapunov(plant: &PlantParams, d: &Design, i: Partition) -> f64 {
    let s = i.submodel(plant);
    let p = &d.riccati.p;
    match d.kind {
        DesignKind::Continuous => {
            let acl = lq::continuous_closed_loop(&s, &d.gains);
            min_sym_eig(&-(acl.transpose() * p + p * &acl))
        }
        DesignKind::Discrete => {
            let acl = lq::sampled_closed_loop(&s, d.period_s, &d.gains);
            min_sym_eig(&(p - acl.transpose() * p * &acl))
        }
    }
}

/// The report of a design across all four partitions.
pub fn report(plant: &PlantParams, d: &Design) -> Report {
    let stability = Partition::ALL
        .into_iter()
        .map(|i| {
            let mut row = dynamic_rows(plant, &d.gains, d.period_s, i);
            let exact = exact_lyapunov(plant, d, i);
            row.lyapunov_min_eig = Some(exact);
            row.lyapunov_holds = Some(exact > 0.0);
            if d.kind == DesignKind::Continuous {
                let printed = paper_26(plant, d, i);
                row.paper_26_min_eig = Some(printed);
                row.paper_26_holds = Some(printed > 0.0);
                row.disagrees_with_paper_26 = Some((printed > 0.0) != (exact > 0.0));
            }
            row
        })
        .collect();
    let p = &d.riccati.p;
    Report {
        partition: Some(d.partition),
        kind: Some(d.kind),
        period_s: d.period_s,
        weights: Some(d.weights.clone()),
        gains: d.gains,
        p: Some(
            (0..p.nrows())
                .map(|r| p.row(r).iter().copied().collect())
                .collect(),
        ),
        riccati_relative_residual: Some(d.riccati.relative_residual),
        friction: plant.linearised_friction(),
        stability,
    }
}

/// The report of explicit gains (no design, so no P: rows 3 and 4 only).
pub fn report_gains(plant: &PlantParams, gains: &Gains, period_s: f64) -> Report {
    Report {
        partition: None,
        kind: None,
        period_s,
        weights: None,
        gains: *gains,
        p: None,
        riccati_relative_residual: None,
        friction: plant.linearised_friction(),
        stability: Partition::ALL
            .into_iter()
            .map(|i| dynamic_rows(plant, gains, period_s, i))
            .collect(),
    }
}

fn yes_no(b: Option<bool>) -> &'static str {
    match b {
        Some(true) => "yes",
        Some(false) => "NO",
        None => "-",
    }
}

fn num(v: Option<f64>) -> String {
    v.map_or_else(|| "-".to_owned(), |v| format!("{v:.4}"))
}

fn eigs(v: &[[f64; 2]]) -> String {
    let mut out = Vec::new();
    let mut skip_conjugate = false;
    for e in v {
        if skip_conjugate {
            skip_conjugate = false;
            continue;
        }
        if e[1].abs() > 1e-9 {
            out.push(format!("{:.4}±{:.4}i", e[0], e[1].abs()));
            skip_conjugate = true;
        } else {
            out.push(format!("{:.4}", e[0]));
        }
    }
    out.join(", ")
}

/// The human-readable table.
pub fn render(r: &Report) -> String {
    let mut s = String::new();
    let head = match (r.partition, r.kind) {
        (Some(p), Some(DesignKind::Continuous)) => format!("continuous LQ design for {p}"),
        (Some(p), Some(DesignKind::Discrete)) => format!("discrete delay-aware LQ design for {p}"),
        _ => "explicit gains (no design, no Lyapunov matrix)".to_owned(),
    };
    s.push_str(&format!(
        "{head}, cycle period {} us\n",
        (r.period_s * 1e6).round()
    ));
    if let Some(w) = &r.weights {
        s.push_str(&format!("  Q = {:?}, r = {}\n", w.q, w.r));
    }
    let g = &r.gains;
    s.push_str(&format!(
        "  gains: K_P = {:.4}  K_V = {:.4}  K_I = {:.4}",
        g.kp, g.kv, g.ki
    ));
    if r.kind == Some(DesignKind::Discrete) || g.ku != 0.0 {
        s.push_str(&format!(
            "  K_U = {:.6} (on the previous torque command)",
            g.ku
        ));
    }
    s.push('\n');
    if let Some(res) = r.riccati_relative_residual {
        s.push_str(&format!("  Riccati relative residual {res:.1e}\n"));
    }
    let f = &r.friction;
    s.push_str(&format!(
        "  linearised friction: a1 = {:.4}, b1 = {:.4}, a2 = {:.4}, b2 = {:.4}, qdot_Msw = {:.4} rad/s\n\n",
        f.a1, f.b1, f.a2, f.b2, f.qdot_sw
    ));
    s.push_str(&format!(
        "{:<9} {:>12} {:>5} {:>12} {:>5}  {:>9} {:>6}  continuous eigenvalues\n",
        "partition", "(26) min eig", "holds", "exact min eig", "holds", "rho(T,d=1)", "stable"
    ));
    let mut notes = Vec::new();
    for row in &r.stability {
        s.push_str(&format!(
            "{:<9} {:>12} {:>5} {:>12} {:>5}  {:>9.6} {:>6}  {}\n",
            row.partition.name(),
            num(row.paper_26_min_eig),
            yes_no(row.paper_26_holds),
            num(row.lyapunov_min_eig),
            yes_no(row.lyapunov_holds),
            row.discrete_spectral_radius,
            yes_no(Some(row.discrete_stable)),
            eigs(&row.continuous_eigenvalues),
        ));
        if row.disagrees_with_paper_26 == Some(true) {
            notes.push(format!(
                "{}: (26) as printed says {}, the exact condition says {}",
                row.partition,
                if row.paper_26_holds == Some(true) {
                    "stable"
                } else {
                    "not shown stable"
                },
                if row.lyapunov_holds == Some(true) {
                    "V decreases"
                } else {
                    "V does not decrease"
                },
            ));
        }
        if row.continuous_stable && !row.discrete_stable {
            notes.push(format!(
                "{}: stable as a continuous loop, unstable sampled at {} us with the one-period PDO delay",
                row.partition,
                (r.period_s * 1e6).round()
            ));
        }
    }
    if !notes.is_empty() {
        s.push_str("\nnotes:\n");
        for n in notes {
            s.push_str(&format!("  - {n}\n"));
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lq::{design_continuous, design_discrete};

    fn row(r: &Report, p: Partition) -> &StabilityRow {
        r.stability.iter().find(|x| x.partition == p).unwrap()
    }

    #[test]
    fn experiment_1_verdicts() {
        // Section 4: designed for BM-high, (26) fails in the low-velocity regimes.
        let d = design_continuous(
            &PlantParams::paper(),
            Partition::BacklashHigh,
            &Weights::paper(),
            1e-3,
        )
        .unwrap();
        let r = report(&PlantParams::paper(), &d);
        assert_eq!(row(&r, Partition::BacklashLow).paper_26_holds, Some(false));
        assert_eq!(row(&r, Partition::ContactLow).paper_26_holds, Some(false));
        assert_eq!(row(&r, Partition::BacklashHigh).paper_26_holds, Some(true));
        // The low-velocity loops are unstable outright: eigenvalues in the right half plane.
        assert!(!row(&r, Partition::BacklashLow).continuous_stable);
        assert!(!row(&r, Partition::ContactLow).continuous_stable);
        // In the design partition (26) reduces to Q: its smallest eigenvalue is 2.5.
        assert!((row(&r, Partition::BacklashHigh).paper_26_min_eig.unwrap() - 2.5).abs() < 1e-9);
    }

    #[test]
    fn experiment_2_verdicts_and_the_disagreement() {
        // Section 4: designed for CM-low, (26) holds in all four partitions.
        let d = design_continuous(
            &PlantParams::paper(),
            Partition::ContactLow,
            &Weights::paper(),
            1e-3,
        )
        .unwrap();
        let r = report(&PlantParams::paper(), &d);
        for p in Partition::ALL {
            assert_eq!(row(&r, p).paper_26_holds, Some(true), "{p}");
            assert!(row(&r, p).continuous_stable, "{p}");
        }
        // But V = x'Px does not decrease in BM-low: (26)'s (dB^2 - 1) overstates the margin
        // when dB = 3 (contact design, backlash active); the closed loop has (2 dB - 1).
        let bm_low = row(&r, Partition::BacklashLow);
        assert_eq!(bm_low.lyapunov_holds, Some(false));
        assert_eq!(bm_low.disagrees_with_paper_26, Some(true));
        // Sampled at 1 kHz with the one-period delay, the backlash loops are unstable.
        assert!(!row(&r, Partition::BacklashLow).discrete_stable);
        assert!(!row(&r, Partition::BacklashHigh).discrete_stable);
        assert!(row(&r, Partition::ContactLow).discrete_stable);
    }

    #[test]
    fn exact_condition_in_the_design_partition_is_q_plus_kt_r_k() {
        // With A_cl = A - BK and the Riccati equation, -(A_cl'P + P A_cl) = Q + P B r^-1 B' P.
        let d = design_continuous(
            &PlantParams::paper(),
            Partition::ContactLow,
            &Weights::paper(),
            1e-3,
        )
        .unwrap();
        let r = report(&PlantParams::paper(), &d);
        let (_, b) = lq::continuous_model(&Partition::ContactLow.submodel(&PlantParams::paper()));
        let p = &d.riccati.p;
        let q = DMatrix::from_diagonal(&nalgebra::DVector::from_vec(vec![100.0, 2.5, 100.0]));
        let expected = min_sym_eig(&(q + p * &b * b.transpose() * p));
        assert!(
            (row(&r, Partition::ContactLow).lyapunov_min_eig.unwrap() - expected).abs()
                < 1e-6 * expected.abs()
        );
    }

    #[test]
    fn discrete_design_rows_and_json_shape() {
        let d = design_discrete(
            &PlantParams::paper(),
            Partition::ContactLow,
            &Weights::paper(),
            1e-3,
        )
        .unwrap();
        let r = report(&PlantParams::paper(), &d);
        assert!(row(&r, Partition::ContactLow).discrete_stable);
        assert_eq!(row(&r, Partition::ContactLow).lyapunov_holds, Some(true));
        assert_eq!(row(&r, Partition::ContactLow).paper_26_min_eig, None);
        let json = serde_json::to_value(&r).unwrap();
        assert_eq!(json["partition"], "CM-low");
        assert_eq!(json["P"].as_array().unwrap().len(), 4);
        for key in [
            "paper_26_min_eig",
            "paper_26_holds",
            "lyapunov_min_eig",
            "lyapunov_holds",
            "continuous_eigenvalues",
            "discrete_spectral_radius",
            "discrete_stable",
        ] {
            assert!(json["stability"][0].get(key).is_some(), "{key}");
        }
        for key in ["kp", "kv", "ki"] {
            assert!(json["gains"][key].is_f64(), "{key}");
        }
        let text = render(&r);
        assert!(text.contains("CM-low") && text.contains("K_U"), "{text}");
    }
}
