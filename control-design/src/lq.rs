//! The LQ designs: continuous (seed eqs. 16-18) and discrete with the one-period command
//! delay of synchronous PDOs, plus the sampled closed loop of any gain set.

use nalgebra::DMatrix;
use plant_model::{Partition, PlantParams, Submodel};
use serde::Serialize;

use super::riccati::{self, RiccatiError, RiccatiSolution};

/// LQ weights on the state (q_M, qdot_M, q_I) and on the torque.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Weights {
    /// State weight Q (3x3, symmetric positive definite), row-major.
    pub q: [[f64; 3]; 3],
    /// Torque weight r > 0.
    pub r: f64,
}

impl Weights {
    /// Diagonal Q.
    pub fn diagonal(q: [f64; 3], r: f64) -> Self {
        Self {
            q: [[q[0], 0.0, 0.0], [0.0, q[1], 0.0], [0.0, 0.0, q[2]]],
            r,
        }
    }

    /// The paper's Q = diag(100, 2.5, 100), r = 1.
    pub fn paper() -> Self {
        Self::diagonal([100.0, 2.5, 100.0], 1.0)
    }

    fn q_matrix(&self) -> DMatrix<f64> {
        DMatrix::from_fn(3, 3, |i, j| self.q[i][j])
    }
}

/// State-feedback gains. The control law is
/// `tau_k = K_P e_k + K_I sum(e) T - K_V qdot_M,k - K_U tau_{k-1}` with `e = q_ref - q_M`
/// (seed eqs. 27/28 form; `K_U` is the delay-state gain of the discrete design, 0 otherwise).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Gains {
    /// Position gain \[Nm/rad\].
    pub kp: f64,
    /// Velocity gain \[Nm s/rad\].
    pub kv: f64,
    /// Integral gain [Nm/(rad s)].
    pub ki: f64,
    /// Gain on the previous (not yet applied) torque command [-].
    #[serde(default)]
    pub ku: f64,
}

impl Gains {
    /// `[K_P, K_V, K_I]` as the row K of `u = -K x`, x = (q_M, qdot_M, q_I).
    fn row3(&self) -> DMatrix<f64> {
        DMatrix::from_row_slice(1, 3, &[self.kp, self.kv, self.ki])
    }
}

/// Continuous or discrete (sampled, delay-aware).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum DesignKind {
    /// CARE on eq. (16).
    Continuous,
    /// DARE on the sampled plant with the one-period delay state.
    Discrete,
}

/// A finished design: gains, and the Riccati solution that produced them.
#[derive(Clone, Debug, PartialEq)]
pub struct Design {
    /// The partition designed for.
    pub partition: Partition,
    /// Continuous or discrete.
    pub kind: DesignKind,
    /// The weights.
    pub weights: Weights,
    /// Cycle period \[s\] (used by the discrete design and the sampled analysis).
    pub period_s: f64,
    /// The gains.
    pub gains: Gains,
    /// The Riccati solution (P is 3x3 continuous, 4x4 discrete).
    pub riccati: RiccatiSolution,
}

/// A and B of seed eq. (16) for a submodel: state (q_M, qdot_M, q_I).
pub fn continuous_model(s: &Submodel) -> (DMatrix<f64>, DMatrix<f64>) {
    let a = DMatrix::from_row_slice(3, 3, &[0.0, 1.0, 0.0, 0.0, -s.b / s.j, 0.0, 1.0, 0.0, 0.0]);
    let b = DMatrix::from_row_slice(3, 1, &[0.0, 1.0 / s.j, 0.0]);
    (a, b)
}

/// Zero-order-hold discretisation of the mechanical part (q_M, qdot_M) at period T:
/// `x+ = Phi x + Gamma tau`, from the exponential of `[[A, B], [0, 0]] T`.
pub fn zoh(s: &Submodel, period_s: f64) -> (DMatrix<f64>, DMatrix<f64>) {
    let m = DMatrix::from_row_slice(
        3,
        3,
        &[0.0, 1.0, 0.0, 0.0, -s.b / s.j, 1.0 / s.j, 0.0, 0.0, 0.0],
    ) * period_s;
    let e = m.exp();
    (
        e.view((0, 0), (2, 2)).into_owned(),
        e.view((0, 2), (2, 1)).into_owned(),
    )
}

/// The sampled plant with the controller's integrator and the command delay, as the loop
/// really runs: state z = (q_M, qdot_M, q_I, tau_{k-1}), input tau_k.
///
/// At SYNC k the drive applies tau_{k-1} (latched from the previous cycle) and samples the
/// state; the controller computes tau_k, which acts from SYNC k+1. The integrator is the
/// controller's own sum, q_I,k+1 = q_I,k + T q_M,k.
pub fn delayed_model(s: &Submodel, period_s: f64) -> (DMatrix<f64>, DMatrix<f64>) {
    let (phi, gamma) = zoh(s, period_s);
    let mut a = DMatrix::<f64>::zeros(4, 4);
    a.view_mut((0, 0), (2, 2)).copy_from(&phi);
    a.view_mut((0, 3), (2, 1)).copy_from(&gamma);
    a[(2, 0)] = period_s;
    a[(2, 2)] = 1.0;
    let mut b = DMatrix::<f64>::zeros(4, 1);
    b[(3, 0)] = 1.0;
    (a, b)
}

/// The sampled, delayed closed loop of `gains` on a submodel (4x4).
pub fn sampled_closed_loop(s: &Submodel, period_s: f64, gains: &Gains) -> DMatrix<f64> {
    let (a, b) = delayed_model(s, period_s);
    let k = DMatrix::from_row_slice(1, 4, &[gains.kp, gains.kv, gains.ki, gains.ku]);
    a - b * k
}

/// The continuous closed loop A_i - B_i K of `gains` on a submodel (3x3; K_U ignored).
pub fn continuous_closed_loop(s: &Submodel, gains: &Gains) -> DMatrix<f64> {
    let (a, b) = continuous_model(s);
    a - b * gains.row3()
}

/// Why a design failed.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum DesignError {
    /// Q is not symmetric positive definite, or r is not positive.
    #[error("weights: {0}")]
    Weights(String),
    /// The cycle period is not positive.
    #[error("cycle period {0} s must be positive")]
    Period(f64),
    /// The Riccati equation has no acceptable solution.
    #[error("LQ design for {partition}: {source}")]
    Riccati {
        /// The partition.
        partition: Partition,
        /// Why.
        #[source]
        source: RiccatiError,
    },
}

fn check_weights(w: &Weights) -> Result<(), DesignError> {
    let q = w.q_matrix();
    if (&q - q.transpose()).amax() > 1e-12 * q.amax() {
        return Err(DesignError::Weights("Q must be symmetric".into()));
    }
    let min = riccati::min_sym_eig(&q);
    if min.is_nan() || min <= 0.0 {
        return Err(DesignError::Weights(format!(
            "Q must be positive definite (smallest eigenvalue {min})"
        )));
    }
    if w.r.is_nan() || w.r <= 0.0 {
        return Err(DesignError::Weights(format!(
            "r = {} must be positive",
            w.r
        )));
    }
    Ok(())
}

/// Continuous LQ design for a partition: CARE on eq. (16), K = r^-1 B' P (eq. 17 without
/// the printed 1/2, which the paper's own numbers do not use).
pub fn design_continuous(
    plant: &PlantParams,
    partition: Partition,
    weights: &Weights,
    period_s: f64,
) -> Result<Design, DesignError> {
    check_weights(weights)?;
    let (a, b) = continuous_model(&partition.submodel(plant));
    let r = DMatrix::from_element(1, 1, weights.r);
    let sol = riccati::care(&a, &b, &weights.q_matrix(), &r)
        .map_err(|source| DesignError::Riccati { partition, source })?;
    let gains = Gains {
        kp: sol.k[(0, 0)],
        kv: sol.k[(0, 1)],
        ki: sol.k[(0, 2)],
        ku: 0.0,
    };
    Ok(Design {
        partition,
        kind: DesignKind::Continuous,
        weights: weights.clone(),
        period_s,
        gains,
        riccati: sol,
    })
}

/// Discrete, delay-aware LQ design: the same weights as a per-sample cost on the sampled
/// plant with the delay state (the delay state itself unweighted), solved as a DARE.
///
/// Scaling Q and r by the period (the rectangle-rule sampling of the continuous cost)
/// does not change the gain, so the weights are used as given.
pub fn design_discrete(
    plant: &PlantParams,
    partition: Partition,
    weights: &Weights,
    period_s: f64,
) -> Result<Design, DesignError> {
    check_weights(weights)?;
    if period_s.is_nan() || period_s <= 0.0 {
        return Err(DesignError::Period(period_s));
    }
    let (a, b) = delayed_model(&partition.submodel(plant), period_s);
    let mut q = DMatrix::<f64>::zeros(4, 4);
    q.view_mut((0, 0), (3, 3)).copy_from(&weights.q_matrix());
    let r = DMatrix::from_element(1, 1, weights.r);
    let sol = riccati::dare(&a, &b, &q, &r)
        .map_err(|source| DesignError::Riccati { partition, source })?;
    let gains = Gains {
        kp: sol.k[(0, 0)],
        kv: sol.k[(0, 1)],
        ki: sol.k[(0, 2)],
        ku: sol.k[(0, 3)],
    };
    Ok(Design {
        partition,
        kind: DesignKind::Discrete,
        weights: weights.clone(),
        period_s,
        gains,
        riccati: sol,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_eq_27_backlash_high_velocity() {
        // Seed eq. (27): tau = 11.54 e + 10 int(e) - 1.55 qdot_M. The paper truncates some
        // gains and rounds others; every gain is within one unit of its last printed digit.
        let d = design_continuous(
            &PlantParams::paper(),
            Partition::BacklashHigh,
            &Weights::paper(),
            1e-3,
        )
        .unwrap();
        assert!((d.gains.kp - 11.54).abs() < 0.01, "{:?}", d.gains);
        assert!((d.gains.kv - 1.55).abs() < 0.01, "{:?}", d.gains);
        assert!((d.gains.ki - 10.0).abs() < 0.01, "{:?}", d.gains);
        assert!(d.riccati.relative_residual < 1e-9);
    }

    #[test]
    fn paper_eq_28_contact_low_velocity() {
        // Seed eq. (28): tau = 17.36 e + 10 int(e) - 19.98 qdot_M.
        let d = design_continuous(
            &PlantParams::paper(),
            Partition::ContactLow,
            &Weights::paper(),
            1e-3,
        )
        .unwrap();
        assert!((d.gains.kp - 17.36).abs() < 0.01, "{:?}", d.gains);
        assert!((d.gains.kv - 19.98).abs() < 0.01, "{:?}", d.gains);
        assert!((d.gains.ki - 10.0).abs() < 0.01, "{:?}", d.gains);
        assert!(d.riccati.relative_residual < 1e-9);
    }

    #[test]
    fn every_design_has_a_small_residual() {
        for p in Partition::ALL {
            for period in [1e-3, 5e-4, 2e-3] {
                let c =
                    design_continuous(&PlantParams::paper(), p, &Weights::paper(), period).unwrap();
                assert!(
                    c.riccati.relative_residual < 1e-9,
                    "{p} continuous {:e}",
                    c.riccati.relative_residual
                );
                let d =
                    design_discrete(&PlantParams::paper(), p, &Weights::paper(), period).unwrap();
                assert!(
                    d.riccati.relative_residual < 1e-9,
                    "{p} discrete {:e}",
                    d.riccati.relative_residual
                );
                assert!(d.riccati.closed_loop_margin < 1.0);
            }
        }
    }

    #[test]
    fn zoh_of_a_pure_inertia() {
        // J qdd = tau (b = 0): Phi = [[1, T], [0, 1]], Gamma = [T^2/2J, T/J].
        let s = Submodel {
            j: 0.02,
            b: 0.0,
            a: 0.0,
        };
        let (phi, gamma) = zoh(&s, 1e-3);
        assert!((phi[(0, 1)] - 1e-3).abs() < 1e-15 && (phi[(1, 1)] - 1.0).abs() < 1e-15);
        assert!((gamma[(0, 0)] - 1e-6 / 0.04).abs() < 1e-15);
        assert!((gamma[(1, 0)] - 1e-3 / 0.02).abs() < 1e-15);
    }

    #[test]
    fn bad_weights_are_errors() {
        let w = Weights::diagonal([100.0, 0.0, 100.0], 1.0);
        assert!(matches!(
            design_continuous(&PlantParams::paper(), Partition::ContactLow, &w, 1e-3),
            Err(DesignError::Weights(_))
        ));
        let w = Weights::diagonal([1.0, 1.0, 1.0], -1.0);
        assert!(matches!(
            design_discrete(&PlantParams::paper(), Partition::ContactLow, &w, 1e-3),
            Err(DesignError::Weights(_))
        ));
        assert!(matches!(
            design_discrete(
                &PlantParams::paper(),
                Partition::ContactLow,
                &Weights::paper(),
                0.0
            ),
            Err(DesignError::Period(_))
        ));
    }
}
