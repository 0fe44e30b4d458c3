//! The Taylor-series step (`method = "taylor"`, the default).
//!
//! Between events every moving part of the plant follows one scalar law: the motor (alone
//! in the gap, or with the load in contact) under `J w' = tau - f(w) [- f_L / K_G]`, where
//! the Stribeck term of `f` is `exp(-dir w / qdot_S)`, and a load in the gap under its own
//! linear friction. So the whole state's Taylor series about the step's start follows from
//! the model's equations by the usual recurrences of automatic differentiation: one `exp`
//! per step, then sums of products of coefficients (the exponential's own recurrence
//! `E' = -(dir / qdot_S) w' E`, and, for the energy ledger when it is kept, the friction
//! power `f(w) w`: a third of the series' products).
//!
//! The step is taken from the motion's last two coefficients (the tail of a series that
//! converges geometrically is below the tolerance when they are), so there is nothing to
//! reject. Events are found on the series itself, each guard (the same functions as
//! `Plant::guards`) a polynomial over the step: one whose bound cannot reach zero over the
//! step is passed over at the cost of one Horner sum; one whose slope cannot change sign is
//! checked at the step's end; any other is sampled with its slope, and a minimum between
//! samples is found and checked (a face grazed inside the step). The first crossing is
//! located by regula falsi (Illinois) to `LOCATE_TOL_S`, without another evaluation of the
//! dynamics.

use super::{
    Bracket, EventKind, FRICTION, GAP_TOLERANCE_RAD, IntegratorConfig, LOCATE_TOL_S,
    MAX_ZERO_PROGRESS_EVENTS, MOTION, Mode, Plant, QL, QM, WL, WM, WORK, Y,
};

/// Order of the series (the highest power of the step kept).
pub(super) const ORDER: usize = 16;
const N1: usize = ORDER + 1;
/// Samples of a guard over a step whose bound does not rule a crossing out.
const SAMPLES: usize = 16;

/// Coefficients of a polynomial in the time since the step's start, lowest power first.
type Poly = [f64; N1];

/// Each state component's Taylor coefficients about the step's start.
pub(super) struct Series {
    /// `c[i][n]`: coefficient `n` of component `i`.
    pub(super) c: [Poly; 6],
    /// Whether the energy ledger's components have series (else they hold still).
    ledger: bool,
}

/// `sum_j a_j b_(n-j)` over slices of length n+1: coefficient n of the product of two
/// series.
#[inline(always)]
fn dot_reversed(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len();
    let b = &b[..n];
    let (mut s0, mut s1) = (0.0, 0.0);
    let mut m = 0;
    while m + 1 < n {
        s0 += a[m] * b[n - 1 - m];
        s1 += a[m + 1] * b[n - 2 - m];
        m += 2;
    }
    if m < n {
        s0 += a[m] * b[n - 1 - m];
    }
    s0 + s1
}

/// `1 / (n + 1)`.
const INV: [f64; ORDER] = {
    let mut inv = [0.0; ORDER];
    let mut n = 0;
    while n < ORDER {
        inv[n] = 1.0 / (n + 1) as f64;
        n += 1;
    }
    inv
};

/// Coefficient `n` of the load's friction power `(coulomb + fvl w_L) w_L`.
fn load_power(coulomb: f64, fvl: f64, wl: &Poly, n: usize) -> f64 {
    let ll = if fvl != 0.0 {
        dot_reversed(&wl[..n + 1], &wl[..n + 1])
    } else {
        0.0
    };
    coulomb * wl[n] + fvl * ll
}

fn eval(p: &Poly, t: f64) -> f64 {
    let mut v = p[ORDER];
    for n in (0..ORDER).rev() {
        v = v * t + p[n];
    }
    v
}

/// Value and slope at `t`.
fn eval_with_slope(p: &Poly, t: f64) -> (f64, f64) {
    let (mut v, mut d) = (p[ORDER], 0.0);
    for n in (0..ORDER).rev() {
        d = d * t + v;
        v = v * t + p[n];
    }
    (v, d)
}

impl Series {
    /// Every coefficient zero.
    fn zero(ledger: bool) -> Self {
        Self {
            c: [[0.0; N1]; 6],
            ledger,
        }
    }

    /// The state `t` after the step's start.
    pub(super) fn state(&self, t: f64) -> Y {
        let mut y = [0.0; 6];
        for (yi, c) in y.iter_mut().zip(&self.c).take(MOTION) {
            *yi = eval(c, t);
        }
        for (yi, c) in y.iter_mut().zip(&self.c).skip(MOTION) {
            *yi = if self.ledger { eval(c, t) } else { c[0] };
        }
        y
    }

    /// The longest step whose truncation error is within the tolerances, from the last two
    /// coefficients of each component of the motion: `|c_N| h^N <= tol` and
    /// `|c_(N-1)| h^(N-1) <= tol` (the energy ledger's components follow the steps).
    pub(super) fn step_limit(&self, y: &Y, tol: &IntegratorConfig) -> f64 {
        let (mut last, mut prev) = (0.0f64, 0.0f64);
        for (c, yi) in self.c.iter().zip(y).take(MOTION) {
            let scale = tol.abs_tol + tol.rel_tol * yi.abs();
            last = last.max(c[ORDER].abs() / scale);
            prev = prev.max(c[ORDER - 1].abs() / scale);
        }
        // The h at which `last h^ORDER` reaches 1: four square roots, ORDER being 16.
        const _: () = assert!(ORDER == 16);
        let h_last = if last > 0.0 {
            1.0 / last.sqrt().sqrt().sqrt().sqrt()
        } else {
            f64::INFINITY
        };
        // The other bound only where it is the tighter one: `prev h^(ORDER-1)` grows with
        // h, so it binds below `h_last` iff it already exceeds 1 there.
        if prev > 0.0 && (h_last == f64::INFINITY || prev * h_last.powi(ORDER as i32 - 1) > 1.0) {
            prev.powf(-1.0 / (ORDER - 1) as f64)
        } else {
            h_last
        }
    }
}

/// The first time in `(0, h]` at which the guard `g` (a polynomial, `g[0] > 0`) is at or
/// below zero, on the triggered side within `LOCATE_TOL_S`; `None` if it stays positive.
fn first_crossing(g: &Poly, h: f64) -> Option<f64> {
    // A bound first: the guard cannot reach zero if its constant term exceeds what all
    // the others together can take away over the step.
    let mut reach = 0.0;
    for n in (1..N1).rev() {
        reach = (reach + g[n].abs()) * h;
    }
    if g[0] > reach {
        return None;
    }
    // Monotone over the step when the slope's own bound keeps it from changing sign: then
    // the guard crosses iff it ends at or below zero.
    let mut slope_reach = 0.0;
    for n in (2..N1).rev() {
        slope_reach = slope_reach * h + n as f64 * g[n].abs();
    }
    if g[1].abs() > slope_reach * h {
        let gh = eval(g, h);
        return (gh <= 0.0).then(|| refine(g, 0.0, g[0], h, gh));
    }
    let (mut a, mut ga, mut sa) = (0.0, g[0], g[1]);
    for j in 1..=SAMPLES {
        let b = h * j as f64 / SAMPLES as f64;
        let (gb, sb) = eval_with_slope(g, b);
        if gb <= 0.0 {
            return Some(refine(g, a, ga, b, gb));
        }
        if sa < 0.0 && sb > 0.0 {
            // A minimum between the samples: the guard may dip below zero and come back.
            let m = minimum(g, a, b);
            let gm = eval(g, m);
            if gm <= 0.0 {
                return Some(refine(g, a, ga, m, gm));
            }
        }
        (a, ga, sa) = (b, gb, sb);
    }
    None
}

/// Where the slope of `g` changes sign from negative to positive in `(a, b)` (bisection).
fn minimum(g: &Poly, mut a: f64, mut b: f64) -> f64 {
    for _ in 0..200 {
        if b - a <= LOCATE_TOL_S {
            break;
        }
        let m = 0.5 * (a + b);
        if eval_with_slope(g, m).1 < 0.0 {
            a = m;
        } else {
            b = m;
        }
    }
    0.5 * (a + b)
}

/// The root of `g` in `(lo, hi]` with `g(lo) > 0 >= g(hi)`: regula falsi with the
/// Illinois modification, bisection where it would leave the bracket. Returns the
/// triggered end of a bracket no wider than `LOCATE_TOL_S`.
fn refine(g: &Poly, lo: f64, glo: f64, hi: f64, ghi: f64) -> f64 {
    let mut b = Bracket::new(lo, glo, hi, ghi);
    for _ in 0..200 {
        if b.done(LOCATE_TOL_S) {
            break;
        }
        let mut s = b.secant();
        if !b.inside(s) {
            s = b.midpoint();
        }
        b.narrow(s, eval(g, s));
    }
    b.hi
}

impl Plant {
    /// [`Plant::fill_series`] into a series of its own (for the tests).
    #[cfg(test)]
    pub(super) fn series(&self) -> Series {
        let mut s = Series::zero(self.ledger);
        self.fill_series(&mut s);
        s
    }

    /// The state's series about now under the held torque and the current mode: the
    /// same right-hand side as [`Plant::derivative`], differentiated to `ORDER`, into `s`,
    /// whose coefficients are all zero (the step's own: its 800 bytes are not moved).
    fn fill_series(&self, s: &mut Series) {
        let p = &self.p;
        let c = &mut s.c;
        for (ci, yi) in c.iter_mut().zip(&self.y) {
            ci[0] = *yi;
        }
        let contact = matches!(self.mode, Mode::Contact(_));
        let (dir, tau, kg) = (self.dir, self.torque, p.gear_ratio);
        let (fc, fv, df) = (p.f_c_nm, p.f_v_nm_s_per_rad, p.f_s_nm - p.f_c_nm);
        let (fcl, fvl) = (self.load.f_c_nm, self.load.f_v_nm_s_per_rad);
        if !self.stuck {
            // The motor (with the load, in contact): J w' = u - dir df E - v w, E = exp(k w).
            let (j, u, v, vl) = if contact {
                (p.j_contact(), tau - dir * (fc + fcl / kg), fv, fvl / kg)
            } else {
                (p.j_m_kgm2, tau - dir * fc, fv, 0.0)
            };
            let k = -dir / p.qdot_s_rad_per_s;
            let j_inv = 1.0 / j;
            let (mut e, mut wd) = ([0.0; N1], [0.0; N1]);
            e[0] = (k * self.y[WM]).exp();
            for n in 0..ORDER {
                // wd[n]: coefficient n of w_M' (= (n+1) w_(n+1)).
                let u = if n == 0 { u } else { 0.0 };
                wd[n] = (u - dir * df * e[n] - v * c[WM][n] - vl * c[WL][n]) * j_inv;
                c[WM][n + 1] = wd[n] * INV[n];
                if contact {
                    c[WL][n + 1] = c[WM][n + 1] / kg;
                }
                // E' = k w_M' E.
                e[n + 1] = k * dot_reversed(&wd[..n + 1], &e[..n + 1]) * INV[n];
            }
            for n in 0..ORDER {
                c[QM][n + 1] = c[WM][n] * INV[n];
                if contact {
                    c[QL][n + 1] = c[WL][n] * INV[n];
                }
            }
            if self.ledger {
                // The motor's friction f = dir (fc + df E) + fv w_M, coefficient by
                // coefficient, so that its power f w_M is one product of series.
                let mut f = [0.0; N1];
                for ((fn_, en), wn) in f.iter_mut().zip(&e).zip(&c[WM]) {
                    *fn_ = dir * df * en + fv * wn;
                }
                f[0] += dir * fc;
                for n in 0..ORDER {
                    c[WORK][n + 1] = tau * c[QM][n + 1];
                    // The friction power f w_M, coefficient n.
                    let mut power = dot_reversed(&f[..n + 1], &c[WM][..n + 1]);
                    if contact {
                        power += load_power(fcl * dir, fvl, &c[WL], n);
                    }
                    c[FRICTION][n + 1] = power * INV[n];
                }
            }
        }
        if !contact && !self.load_stopped {
            if fcl == 0.0 && fvl == 0.0 {
                // The load in the gap without friction (the paper's): it coasts.
                c[QL][1] = c[WL][0];
            } else {
                // The load in the gap under its own (linear) friction.
                let ld = self.load_dir;
                for n in 0..ORDER {
                    let push = if n == 0 { fcl * ld } else { 0.0 };
                    c[WL][n + 1] = -(push + fvl * c[WL][n]) / p.j_l_kgm2 * INV[n];
                    c[QL][n + 1] = c[WL][n] * INV[n];
                    if self.ledger {
                        c[FRICTION][n + 1] += load_power(fcl * ld, fvl, &c[WL], n) * INV[n];
                    }
                }
            }
        }
    }

    /// Guard `i` of [`Plant::guards`] as a polynomial over the step, into `g` (every
    /// coefficient written).
    fn guard_series(&self, s: &Series, i: usize, g: &mut Poly) {
        let p = &self.p;
        let (kg, beta) = (p.gear_ratio, p.backlash_rad + GAP_TOLERANCE_RAD);
        match (self.mode, i) {
            (_, 0) => {
                for (gn, w) in g.iter_mut().zip(&s.c[WM]) {
                    *gn = w * self.dir;
                }
            }
            (Mode::Backlash, 1 | 2) => {
                let sign = if i == 1 { 1.0 } else { -1.0 };
                for ((gn, ql), qm) in g.iter_mut().zip(&s.c[QL]).zip(&s.c[QM]) {
                    *gn = sign * (kg * ql - qm);
                }
                g[0] += beta;
            }
            (Mode::Backlash, _) => {
                for (gn, w) in g.iter_mut().zip(&s.c[WL]) {
                    *gn = w * self.load_dir;
                }
            }
            (Mode::Contact(side), _) => {
                // The contact force of `contact_force`, with the acceleration a_n = (n+1)
                // w_(n+1) (one degree less than the velocity's series).
                let (fcl, fvl) = (self.load.f_c_nm, self.load.f_v_nm_s_per_rad);
                for (n, gn) in g.iter_mut().enumerate() {
                    let a = s.c[WM].get(n + 1).map_or(0.0, |w| (n + 1) as f64 * w);
                    let fl = if n == 0 { fcl * self.dir } else { 0.0 } + fvl * s.c[WL][n];
                    *gn = side.sign() * (p.j_l_kgm2 * a / kg + fl) / kg;
                }
            }
        }
    }

    /// One Taylor step of at most `dt` (shorter where the tolerance asks, or up to the
    /// first event in it).
    pub(super) fn taylor_step(&mut self, dt: f64) {
        let mut s = Series::zero(self.ledger);
        self.fill_series(&mut s);
        let h = dt.min(s.step_limit(&self.y, &self.integrator));
        let guards = self.guards(&self.y);
        let mut first: Option<(f64, usize)> = None;
        let mut g = [0.0; N1];
        for (i, (_, g0)) in guards.iter().enumerate() {
            if *g0 == f64::INFINITY {
                continue;
            }
            self.guard_series(&s, i, &mut g);
            let at = if g[0] <= 0.0 {
                // Already on the event surface: due now if the guard goes on down.
                (eval(&g, h) < 0.0).then_some(0.0)
            } else {
                first_crossing(&g, h)
            };
            if let Some(at) = at
                && first.is_none_or(|(t, _)| at < t)
            {
                first = Some((at, i));
            }
        }
        match first {
            Some((at, i)) if !(at < 1e-15 && self.zero_progress >= MAX_ZERO_PROGRESS_EVENTS) => {
                self.zero_progress = if at < 1e-15 {
                    self.zero_progress + 1
                } else {
                    0
                };
                self.y = s.state(at);
                self.t += at;
                let kind: EventKind = guards[i].0;
                self.handle(kind, i == 1);
            }
            _ => {
                // No event, or events keep firing without time passing (the Zeno guard
                // of `step`): take the step.
                if first.is_some() {
                    self.zero_progress = 0;
                }
                self.y = s.state(h);
                self.t += h;
            }
        }
    }
}
