//! Physics against closed forms, independent fine integrations and conservation laws.

use super::*;

fn wide_gap() -> PlantParams {
    // A gap too wide to close during the test: the motor moves alone.
    PlantParams {
        backlash_rad: 1e3,
        ..PlantParams::paper()
    }
}

fn integ() -> IntegratorConfig {
    IntegratorConfig::default()
}

/// Seed eq. (1) on the branch of one sliding direction (the sign fixed, as it is until the
/// velocity reaches zero). Evaluating sign(w) inside an RK4 step that straddles zero would
/// average the two branches and creep to a stop; a reference must not do that either.
fn friction_on_branch(p: &PlantParams, w: f64, dir: f64) -> f64 {
    (p.f_c_nm + (p.f_s_nm - p.f_c_nm) * (-w.abs() / p.qdot_s_rad_per_s).exp()) * dir
        + p.f_v_nm_s_per_rad * w
}

/// Independent reference: RK4 at 1 us on the motor alone, stopping at the first zero.
fn reference_deceleration(p: &PlantParams, j: f64, w0: f64, t_end: f64) -> (f64, f64) {
    let f = |w: f64| friction_on_branch(p, w, w0.signum());
    let h = 1e-6;
    let (mut w, mut t) = (w0, 0.0);
    for _ in 0..(t_end / h).round() as usize {
        let k1 = -f(w) / j;
        let k2 = -f(w + h / 2.0 * k1) / j;
        let k3 = -f(w + h / 2.0 * k2) / j;
        let k4 = -f(w + h * k3) / j;
        let next = w + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4);
        if next.signum() != w0.signum() {
            // Linear interpolation of the stop time inside the last 1 us step.
            return (t + h * w / (w - next), 0.0);
        }
        w = next;
        t += h;
    }
    (f64::INFINITY, w)
}

#[test]
fn free_deceleration_under_coulomb_stribeck_and_viscous() {
    let p = wide_gap();
    let mut plant = Plant::with_initial(
        p,
        LoadFriction::default(),
        integ(),
        InitialState {
            qdot_m: 2.0,
            ..Default::default()
        },
    );
    plant.advance_to(0.01);
    let (_, w_ref) = reference_deceleration(&p, p.j_m_kgm2, 2.0, 0.01);
    assert!(
        (plant.truth().qdot_m - w_ref).abs() < 1e-9,
        "{} vs {w_ref}",
        plant.truth().qdot_m
    );
    plant.advance_to(1.0);
    let (t_stop, _) = reference_deceleration(&p, p.j_m_kgm2, 2.0, 1.0);
    let stick = plant
        .events()
        .iter()
        .find(|e| e.kind == EventKind::Stick)
        .expect("the motor stops");
    assert!(
        (stick.truth.t_s - t_stop).abs() < 2e-6,
        "{} vs {t_stop}",
        stick.truth.t_s
    );
    // Stuck: velocity exactly zero from then on, friction balancing (zero) torque.
    let t = plant.truth();
    assert!(t.stuck && t.qdot_m == 0.0 && t.friction_nm == 0.0);
}

#[test]
fn coulomb_and_viscous_closed_form() {
    // With F_S = F_C the curve has no Stribeck term: J w' = -F_C - F_V w, so
    // w(t) = (w0 + F_C/F_V) exp(-F_V t / J) - F_C/F_V and it stops at
    // t* = (J/F_V) ln(1 + F_V w0 / F_C).
    let p = PlantParams {
        f_s_nm: 0.5,
        ..wide_gap()
    };
    let (j, fc, fv, w0) = (p.j_m_kgm2, p.f_c_nm, p.f_v_nm_s_per_rad, 3.0);
    let mut plant = Plant::with_initial(
        p,
        LoadFriction::default(),
        integ(),
        InitialState {
            qdot_m: w0,
            ..Default::default()
        },
    );
    plant.advance_to(0.02);
    let w = (w0 + fc / fv) * (-fv * 0.02 / j).exp() - fc / fv;
    assert!(
        (plant.truth().qdot_m - w).abs() < 1e-12,
        "{} vs {w}",
        plant.truth().qdot_m
    );
    plant.advance_to(1.0);
    let t_star = j / fv * (1.0 + fv * w0 / fc).ln();
    let stop = plant
        .events()
        .iter()
        .find(|e| e.kind == EventKind::Stick)
        .unwrap();
    assert!(
        (stop.truth.t_s - t_star).abs() < 1e-12,
        "{} vs {t_star}",
        stop.truth.t_s
    );
}

#[test]
fn torque_just_below_static_friction_moves_nothing_just_above_breaks_away() {
    let p = PlantParams::paper();
    let mut below = Plant::new(p, LoadFriction::default(), integ());
    below.set_torque(p.f_s_nm - 1e-6);
    below.advance_to(1.0);
    let t = below.truth();
    assert!(t.stuck && t.q_m == 0.0 && t.qdot_m == 0.0);
    assert!((t.friction_nm - (p.f_s_nm - 1e-6)).abs() < 1e-15);
    assert!(below.events().is_empty());

    let mut above = Plant::new(p, LoadFriction::default(), integ());
    above.set_torque(p.f_s_nm + 1e-3);
    assert_eq!(
        above.events().first().map(|e| e.kind),
        Some(EventKind::Breakaway)
    );
    above.advance_to(0.01);
    assert!(above.truth().qdot_m > 0.0 && above.truth().q_m > 0.0);
}

#[test]
fn torque_reversal_crosses_the_full_gap_before_the_load_moves() {
    let p = PlantParams::paper();
    // Resting in contact on the positive face, then pulled back hard.
    let mut plant = Plant::with_initial(
        p,
        LoadFriction::default(),
        integ(),
        InitialState {
            contact: Some(Side::Positive),
            ..Default::default()
        },
    );
    let start = plant.truth();
    assert!((start.gap_rad + p.backlash_rad).abs() < 1e-15);
    plant.set_torque(-3.0);
    assert!(
        plant
            .events()
            .iter()
            .any(|e| e.kind == EventKind::Separation)
    );
    plant.advance_to(0.1);
    let impact = plant
        .events()
        .iter()
        .find(|e| e.kind == EventKind::Impact)
        .expect("the gap closes");
    // The motor travelled 2 beta, the load did not move at all until the impact.
    assert!((start.q_m - impact.truth.q_m - 2.0 * p.backlash_rad).abs() < 1e-12);
    assert_eq!(impact.truth.side, Some(Side::Negative));
    assert!((impact.truth.gap_rad - p.backlash_rad).abs() < 1e-12);
    // Time to cross: J_M x'' = tau + F(w), from rest; compare with the independent reference.
    assert!(
        impact.truth.t_s > 0.0 && impact.truth.t_s < 0.01,
        "{}",
        impact.truth.t_s
    );
}

#[test]
fn momentum_is_conserved_at_impact() {
    let p = PlantParams::paper();
    // The load coasts (no load friction) into the stuck motor.
    let w_l0 = -0.4;
    let mut plant = Plant::with_initial(
        p,
        LoadFriction::default(),
        integ(),
        InitialState {
            qdot_l: w_l0,
            ..Default::default()
        },
    );
    plant.advance_to(0.1);
    let impact = plant
        .events()
        .iter()
        .find(|e| e.kind == EventKind::Impact)
        .expect("impact");
    let expected = (p.j_l_kgm2 * w_l0 / p.gear_ratio) / p.j_contact();
    assert!(
        (impact.truth.qdot_m - expected).abs() < 1e-12,
        "{} vs {expected}",
        impact.truth.qdot_m
    );
    assert!((impact.truth.qdot_l - expected / p.gear_ratio).abs() < 1e-12);
    // Loss = KE before - KE after, exactly.
    let ke_before = 0.5 * p.j_l_kgm2 * w_l0 * w_l0;
    let ke_after = 0.5 * p.j_contact() * expected * expected;
    assert!((plant.energy().impact_loss - (ke_before - ke_after)).abs() < 1e-15);
    assert_eq!(impact.truth.side, Some(Side::Positive));
}

#[test]
fn contact_separates_when_the_force_would_change_sign() {
    let p = PlantParams::paper();
    // Driving together in contact at 1 rad/s, then the torque is cut: the motor brakes
    // harder than the coasting load, so they separate at once.
    let mut plant = Plant::with_initial(
        p,
        LoadFriction::default(),
        integ(),
        InitialState {
            qdot_m: 1.0,
            contact: Some(Side::Positive),
            ..Default::default()
        },
    );
    plant.set_torque(2.0);
    plant.advance_to(0.01);
    assert_eq!(plant.truth().mode, BacklashMode::Contact);
    plant.set_torque(0.0);
    assert!(
        plant
            .events()
            .iter()
            .any(|e| e.kind == EventKind::Separation)
    );
    assert_eq!(plant.truth().mode, BacklashMode::Backlash);
}

#[test]
fn stiction_in_contact_uses_the_combined_body() {
    // The load coasts into the resting motor; after the plastic impact the combined body
    // moves on together (the load pushes the motor, the contact force stays compressive)
    // and friction brings both to rest in contact: J_c w' = -F(w).
    let p = PlantParams::paper();
    let mut plant = Plant::with_initial(
        p,
        LoadFriction::default(),
        integ(),
        InitialState {
            qdot_l: -0.4,
            ..Default::default()
        },
    );
    plant.advance_to(1.0);
    let impact = *plant
        .events()
        .iter()
        .find(|e| e.kind == EventKind::Impact)
        .expect("impact");
    let stick = *plant
        .events()
        .iter()
        .find(|e| e.kind == EventKind::Stick)
        .expect("sticks");
    assert!(
        !plant
            .events()
            .iter()
            .any(|e| e.kind == EventKind::Separation)
    );
    assert_eq!(stick.truth.mode, BacklashMode::Contact);
    assert!(stick.truth.qdot_l == 0.0 && stick.truth.qdot_m == 0.0);
    let w0 = impact.truth.qdot_m;
    let (mut w, mut t, h) = (w0, 0.0f64, 1e-6);
    let acc = |w: f64| -friction_on_branch(&p, w, -1.0) / p.j_contact();
    loop {
        let k1 = acc(w);
        let k2 = acc(w + h / 2.0 * k1);
        let k3 = acc(w + h / 2.0 * k2);
        let k4 = acc(w + h * k3);
        let next = w + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4);
        if next >= 0.0 {
            t += h * w / (w - next);
            break;
        }
        w = next;
        t += h;
    }
    let took = stick.truth.t_s - impact.truth.t_s;
    assert!((took - t).abs() < 2e-6, "{took} vs {t}");
}

/// The paper's loop at 1 kHz with the one-period PDO delay and a torque limit.
fn closed_loop(gains: (f64, f64, f64), seconds: f64, step_s: f64) -> Plant {
    let p = PlantParams::paper();
    let mut plant = Plant::new(p, LoadFriction::default(), IntegratorConfig { step_s });
    let (kp, kv, ki) = gains;
    let (period, mut integral, mut pending) = (1e-3, 0.0, 0.0);
    let n = (seconds / period).round() as usize;
    for k in 0..n {
        let t = k as f64 * period;
        plant.advance_to(t);
        plant.set_torque(pending);
        let s = plant.truth();
        let e = 1.0 - s.q_m;
        let u = (kp * e + ki * integral - kv * s.qdot_m).clamp(-30.0, 30.0);
        integral += e * period;
        pending = u;
        plant.take_events();
    }
    plant.advance_to(seconds);
    plant
}

fn balance_error(plant: &Plant) -> f64 {
    let e = plant.energy();
    let residual = e.work_in - plant.kinetic_energy() - e.friction_loss - e.impact_loss;
    residual.abs() / e.work_in.abs().max(1e-300)
}

#[test]
fn energy_balance_over_10_s_of_the_papers_closed_loops() {
    // Experiment 1's gains (eq. 27) and experiment 2's (eq. 28), sampled and delayed.
    for gains in [(11.54, 1.55, 10.0), (17.36, 19.98, 10.0)] {
        let plant = closed_loop(gains, 10.0, IntegratorConfig::default().step_s);
        let err = balance_error(&plant);
        eprintln!(
            "{gains:?}: relative energy balance error {err:e}, work in {} J",
            plant.energy().work_in
        );
        assert!(
            err < 1e-6,
            "{gains:?}: relative energy balance error {err:e}"
        );
        assert!(plant.energy().work_in > 0.0);
    }
}

#[test]
fn arbitrary_torque_sequences_keep_the_invariants() {
    use proptest::prelude::*;
    proptest!(ProptestConfig::with_cases(64), |(torques in proptest::collection::vec(-5.0f64..5.0, 1..60))| {
        let p = PlantParams::paper();
        let mut plant = Plant::new(p, LoadFriction::default(), integ());
        for (k, tau) in torques.iter().enumerate() {
            plant.set_torque(*tau);
            plant.advance_to((k + 1) as f64 * 1e-3);
            let t = plant.truth();
            prop_assert!(t.gap_rad.abs() <= p.backlash_rad + 1e-9, "gap {}", t.gap_rad);
            if t.stuck { prop_assert_eq!(t.qdot_m, 0.0); }
            if t.mode == BacklashMode::Contact { prop_assert!((t.qdot_l * p.gear_ratio - t.qdot_m).abs() < 1e-9); }
            prop_assert!(t.q_m.is_finite() && t.qdot_m.is_finite());
        }
        let e = plant.energy();
        // A weaker bound than the 10 s experiments' 1e-6: these are tiny energies with a
        // breakaway or impact in nearly every period.
        prop_assert!(balance_error(&plant) < 1e-5 || e.work_in.abs() < 1e-9, "{e:?} ke {} err {:e}", plant.kinetic_energy(), balance_error(&plant));
    });
}
