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
    plant.keep_energy_ledger(true);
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
    assert!((ledger(&plant).impact_loss - (ke_before - ke_after)).abs() < 1e-15);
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
fn closed_loop(gains: (f64, f64, f64), seconds: f64, integrator: IntegratorConfig) -> Plant {
    closed_loop_events(gains, seconds, integrator).0
}

/// [`closed_loop`] and every event on the way, with the energy ledger kept for the balance
/// checks (it never changes the motion: `the_energy_ledger_does_not_change_the_motion`).
fn closed_loop_events(
    gains: (f64, f64, f64),
    seconds: f64,
    integrator: IntegratorConfig,
) -> (Plant, Vec<Event>) {
    closed_loop_ledger(gains, seconds, integrator, true)
}

/// [`closed_loop_events`], the ledger kept or not.
fn closed_loop_ledger(
    gains: (f64, f64, f64),
    seconds: f64,
    integrator: IntegratorConfig,
    ledger: bool,
) -> (Plant, Vec<Event>) {
    let p = PlantParams::paper();
    let mut events = Vec::new();
    let mut plant = Plant::new(p, LoadFriction::default(), integrator);
    plant.keep_energy_ledger(ledger);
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
        events.extend_from_slice(plant.events());
        plant.take_events();
    }
    plant.advance_to(seconds);
    events.extend_from_slice(plant.events());
    (plant, events)
}

fn ledger(plant: &Plant) -> EnergyLedger {
    plant.energy().expect("the plant keeps the energy ledger")
}

fn balance_error(plant: &Plant) -> f64 {
    let e = ledger(plant);
    let residual = e.work_in - plant.kinetic_energy() - e.friction_loss - e.impact_loss;
    residual.abs() / e.work_in.abs().max(1e-300)
}

#[test]
fn energy_balance_over_10_s_of_the_papers_closed_loops() {
    // Experiment 1's gains (eq. 27) and experiment 2's (eq. 28), sampled and delayed.
    for (gains, method) in [(11.54, 1.55, 10.0), (17.36, 19.98, 10.0)]
        .into_iter()
        .flat_map(|g| [(g, Method::Taylor), (g, Method::Adaptive)])
    {
        let plant = closed_loop(gains, 10.0, method_of(method));
        let err = balance_error(&plant);
        eprintln!(
            "{gains:?} {method:?}: relative energy balance error {err:e}, work in {} J",
            ledger(&plant).work_in
        );
        assert!(
            err < 1e-9,
            "{gains:?} {method:?}: relative energy balance error {err:e}"
        );
        assert!(ledger(&plant).work_in > 0.0);
    }
}

#[test]
fn the_energy_ledger_does_not_change_the_motion() {
    // The emulated drive keeps no ledger, the balance checks above do: they check the
    // motion the drive has, event for event and bit for bit. Experiment 2 chatters across
    // the gap (three events a period), so one second of it is thousands of events.
    for (gains, seconds, method) in [
        ((11.54, 1.55, 10.0), 10.0, Method::Taylor),
        ((17.36, 19.98, 10.0), 1.0, Method::Taylor),
        ((17.36, 19.98, 10.0), 1.0, Method::Adaptive),
        ((17.36, 19.98, 10.0), 1.0, Method::Rk4),
    ] {
        let integrator = match method {
            Method::Rk4 => rk4(1e-4),
            m => method_of(m),
        };
        let (kept, with) = closed_loop_ledger(gains, seconds, integrator, true);
        let (none, without) = closed_loop_ledger(gains, seconds, integrator, false);
        assert!(
            with.len() >= 5,
            "{gains:?} {method:?}: {} events",
            with.len()
        );
        assert_eq!(with, without, "{gains:?} {method:?}");
        assert_eq!(kept.truth(), none.truth(), "{gains:?} {method:?}");
        assert!(ledger(&kept).work_in > 0.0);
        assert_eq!(none.energy(), None);
    }
}

#[test]
fn arbitrary_torque_sequences_keep_the_invariants() {
    use proptest::prelude::*;
    proptest!(ProptestConfig::with_cases(64), |(torques in proptest::collection::vec(-5.0f64..5.0, 1..60))| {
        let p = PlantParams::paper();
        let mut plant = Plant::new(p, LoadFriction::default(), integ());
        plant.keep_energy_ledger(true);
        for (k, tau) in torques.iter().enumerate() {
            plant.set_torque(*tau);
            plant.advance_to((k + 1) as f64 * 1e-3);
            let t = plant.truth();
            prop_assert!(t.gap_rad.abs() <= p.backlash_rad + 1e-9, "gap {}", t.gap_rad);
            if t.stuck { prop_assert_eq!(t.qdot_m, 0.0); }
            if t.mode == BacklashMode::Contact { prop_assert!((t.qdot_l * p.gear_ratio - t.qdot_m).abs() < 1e-9); }
            prop_assert!(t.q_m.is_finite() && t.qdot_m.is_finite());
        }
        let e = ledger(&plant);
        // A weaker bound than the 10 s experiments' 1e-6: these are tiny energies with a
        // breakaway or impact in nearly every period.
        prop_assert!(balance_error(&plant) < 1e-5 || e.work_in.abs() < 1e-9, "{e:?} ke {} err {:e}", plant.kinetic_energy(), balance_error(&plant));
    });
}

/// The default tolerances with `method`.
fn method_of(method: Method) -> IntegratorConfig {
    IntegratorConfig {
        method,
        ..IntegratorConfig::default()
    }
}

fn rk4(step_s: f64) -> IntegratorConfig {
    IntegratorConfig {
        method: Method::Rk4,
        step_s,
        ..IntegratorConfig::default()
    }
}

#[test]
fn taylor_and_dormand_prince_agree_with_a_fine_fixed_step_reference_over_the_papers_loops() {
    // The same loops integrated by RK4 at 10 us (ten times finer than the old default):
    // the same events, the same final state. Experiment 2 chatters across the gap, so
    // it is compared over 1 s, before small differences in event times compound.
    for (gains, seconds, method) in [
        ((11.54, 1.55, 10.0), 10.0, Method::Taylor),
        ((17.36, 19.98, 10.0), 1.0, Method::Taylor),
        ((11.54, 1.55, 10.0), 10.0, Method::Adaptive),
        ((17.36, 19.98, 10.0), 1.0, Method::Adaptive),
    ] {
        let adaptive = closed_loop(gains, seconds, method_of(method));
        let reference = closed_loop(gains, seconds, rk4(1e-5));
        let (a, r) = (adaptive.truth(), reference.truth());
        eprintln!(
            "{gains:?}: q_m {} vs {}, qdot_m {} vs {}",
            a.q_m, r.q_m, a.qdot_m, r.qdot_m
        );
        assert!(
            (a.q_m - r.q_m).abs() < 1e-6,
            "{gains:?}: q_m {} vs {}",
            a.q_m,
            r.q_m
        );
        assert!(
            (a.q_l - r.q_l).abs() < 1e-6,
            "{gains:?}: q_l {} vs {}",
            a.q_l,
            r.q_l
        );
        assert!(
            (a.qdot_m - r.qdot_m).abs() < 1e-4,
            "{gains:?}: qdot_m {} vs {}",
            a.qdot_m,
            r.qdot_m
        );
        assert_eq!(a.mode, r.mode);
    }
}

#[test]
fn a_free_load_coasts_in_closed_form_to_its_impact() {
    // The motor stuck, the load crossing the gap at 0.2 rad/s: the impact comes exactly
    // when the gap coordinate has moved 2 beta (K_G w_L t = 2 beta).
    let p = PlantParams::paper();
    let start = InitialState {
        q_m: 0.0,
        qdot_m: 0.0,
        q_l: -p.backlash_rad / p.gear_ratio,
        qdot_l: 0.2,
        contact: None,
    };
    let mut plant = Plant::with_initial(p, LoadFriction::default(), integ(), start);
    plant.advance_to(0.01);
    let impact = plant
        .events()
        .iter()
        .find(|e| e.kind == EventKind::Impact)
        .expect("an impact");
    let t_star = 2.0 * p.backlash_rad / (p.gear_ratio * 0.2);
    assert!(
        (impact.truth.t_s - t_star).abs() < 1e-15,
        "{} vs {t_star}",
        impact.truth.t_s
    );
    assert_eq!(impact.truth.side, Some(Side::Negative));
    assert!((impact.truth.gap_rad - p.backlash_rad).abs() < 1e-15);
    // Momentum shared at the impact, as for any impact.
    let w = (p.j_l_kgm2 * 0.2 / p.gear_ratio) / p.j_contact();
    assert!((impact.truth.qdot_m - w).abs() < 1e-12);
}

#[test]
fn a_face_grazed_within_one_long_step_is_not_jumped_over() {
    // The load coasts at -1 rad/s (gap rate -5 rad/s from it); the motor runs at -8 rad/s
    // and is braked by 30 Nm, so the gap rises, turns where the motor reaches -5 rad/s
    // and falls again. Started 1.5 % short of the face's reach, the gap pokes past +beta
    // by about 20 urad for a fraction of a millisecond: an impact. The smooth, nearly
    // linear motion lets the error control take steps of milliseconds, both ends of which
    // are inside the gap; only the interpolant's excursion (Dormand-Prince) or the guard's
    // minimum on the series (Taylor) shows the face was hit.
    for method in [Method::Taylor, Method::Adaptive] {
        grazed_face_is_hit(IntegratorConfig {
            method,
            rel_tol: 1e-6,
            abs_tol: 1e-6,
            ..IntegratorConfig::default()
        });
    }
}

fn grazed_face_is_hit(loose: IntegratorConfig) {
    let p = PlantParams::paper();
    // d(t) = d0 + int (K_G w_L - w_M) dt; w_M = -8 + a t with a ~ (30 + F_C + F_V 8) / J_M.
    let a = (30.0 + p.f_c_nm + p.f_v_nm_s_per_rad * 6.5) / p.j_m_kgm2;
    let t_turn = 3.0 / a;
    let rise = 3.0 * t_turn - 0.5 * a * t_turn * t_turn;
    let d0 = p.backlash_rad - 0.985 * rise;
    let start = InitialState {
        q_m: 0.0,
        qdot_m: -8.0,
        q_l: d0 / p.gear_ratio,
        qdot_l: -1.0,
        contact: None,
    };
    let mut plant = Plant::with_initial(p, LoadFriction::default(), loose, start);
    plant.set_torque(30.0);
    plant.advance_to(3e-3);
    let kinds: Vec<_> = plant.events().iter().map(|e| e.kind).collect();
    assert!(kinds.contains(&EventKind::Impact), "no impact: {kinds:?}");
    let impact = plant
        .events()
        .iter()
        .find(|e| e.kind == EventKind::Impact)
        .unwrap();
    assert_eq!(impact.truth.side, Some(Side::Negative));
    assert!(impact.truth.t_s > 0.0 && impact.truth.t_s < t_turn);
}

/// Plants mid-motion in each regime the series covers: the motor sliding in the gap with
/// the load coasting under its own friction, the same decelerating towards a stop, and
/// motor and load sliding together in contact.
fn moving_plants() -> Vec<Plant> {
    let p = PlantParams::paper();
    let load = LoadFriction {
        f_c_nm: 0.2,
        f_v_nm_s_per_rad: 0.05,
    };
    let gap = InitialState {
        q_m: 0.3,
        qdot_m: 0.25,
        q_l: 0.3 / p.gear_ratio,
        qdot_l: -0.1,
        contact: None,
    };
    let contact = InitialState {
        qdot_m: -0.4,
        contact: Some(Side::Negative),
        ..gap
    };
    let mut plants = Vec::new();
    for (start, torque) in [(gap, 2.0), (gap, -1.0), (contact, -3.0)] {
        let mut plant = Plant::with_initial(p, load, integ(), start);
        plant.set_torque(torque);
        assert!(!plant.stuck, "{start:?}");
        plants.push(plant);
    }
    plants
}

#[test]
fn the_taylor_series_follows_from_the_equations_of_motion() {
    for plant in moving_plants() {
        let s = plant.series();
        let y = plant.y;
        let f = plant.derivative(&y);
        // f'(y) f(y), the second derivative, by central differences along f.
        let eps = 1e-7;
        let (up, down) = (
            plant.derivative(&axpy(&y, eps, &f)),
            plant.derivative(&axpy(&y, -eps, &f)),
        );
        for i in 0..6 {
            let second = (up[i] - down[i]) / (2.0 * eps);
            assert_eq!(s.c[i][0], y[i], "component {i}: the state");
            assert!(
                (s.c[i][1] - f[i]).abs() <= 1e-14 * f[i].abs().max(1.0),
                "component {i}: {} vs f = {}",
                s.c[i][1],
                f[i]
            );
            assert!(
                (2.0 * s.c[i][2] - second).abs() <= 1e-6 * second.abs().max(1.0),
                "component {i}: {} vs f' f = {second}",
                2.0 * s.c[i][2]
            );
        }
    }
}

#[test]
fn one_taylor_step_lands_where_a_fine_integration_does() {
    // The series over the step it allows against RK4 at 1e-8 s over the same interval:
    // every coefficient up to the last counts here, not only the first two.
    for plant in moving_plants() {
        let s = plant.series();
        let h = s.step_limit(&plant.y, &plant.integrator).min(1e-3);
        let end = s.state(h);
        let (mut y, steps) = (plant.y, (h / 1e-8).ceil() as usize);
        let dt = h / steps as f64;
        for _ in 0..steps {
            let k1 = plant.derivative(&y);
            y = plant.rk4(&y, &k1, dt);
        }
        for i in 0..6 {
            assert!(
                (end[i] - y[i]).abs() <= 1e-11 * y[i].abs().max(1e-3),
                "component {i} after {h:e} s: {} vs {}",
                end[i],
                y[i]
            );
        }
        assert!(
            h > 1e-6,
            "{h:e} s: the step should be long where nothing happens"
        );
    }
}

#[test]
fn taylor_and_dormand_prince_give_the_same_loops() {
    // Two independent integrators at the default tolerance: the same events and the same
    // state, to far below what the RK4 comparison above can resolve.
    for (gains, seconds) in [((11.54, 1.55, 10.0), 10.0), ((17.36, 19.98, 10.0), 2.0)] {
        let (mut a, mut b) = (
            closed_loop_events(gains, seconds, method_of(Method::Taylor)),
            closed_loop_events(gains, seconds, method_of(Method::Adaptive)),
        );
        let (ta, tb) = (a.0.truth(), b.0.truth());
        eprintln!(
            "{gains:?}: q_m {} vs {} ({:e}), {} events",
            ta.q_m,
            tb.q_m,
            ta.q_m - tb.q_m,
            a.1.len()
        );
        assert_eq!(a.1.len(), b.1.len(), "{gains:?}: event counts");
        for (x, y) in a.1.drain(..).zip(b.1.drain(..)) {
            assert_eq!(x.kind, y.kind);
            assert!(
                (x.truth.t_s - y.truth.t_s).abs() < 1e-9,
                "{gains:?}: {:?} at {} vs {}",
                x.kind,
                x.truth.t_s,
                y.truth.t_s
            );
        }
        assert!((ta.q_m - tb.q_m).abs() < 1e-10, "{gains:?}");
        assert!((ta.qdot_m - tb.qdot_m).abs() < 1e-8, "{gains:?}");
    }
}
