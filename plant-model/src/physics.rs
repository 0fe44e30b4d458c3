//! The geared load of the seed paper, integrated exactly enough to trust: motor inertia with
//! Stribeck friction and real stiction (seed eq. 1), the inertia-driven backlash model
//! (eqs. 2-4, Nordin & Gutman 2002), plastic impact at gap closure, separation when the
//! contact force would change sign. No I/O, no clock: time is an argument.
//!
//! Between events the state follows a smooth ODE. What has a closed form is stepped in closed
//! form: nothing moves while the motor is stuck and the load is at rest or in contact; a
//! free load coasts across the gap at constant velocity to its impact, located exactly.
//! The rest is integrated by default from the state's Taylor series, which the model's
//! equations give to any order (the `taylor` module: one `exp` a step, steps of tens of
//! microseconds through the Stribeck region where an embedded Runge-Kutta pair takes a few),
//! or by the Dormand-Prince 5(4) pair with error control, or, as a reference, classical RK4
//! at a fixed step. Events (velocity zero crossing, breakaway, gap closure, separation,
//! load stop) are located inside the step to 1e-14 s, on the series itself or, for the
//! Runge-Kutta methods, by a safeguarded regula falsi (Illinois) on the step fraction, and
//! the state is put on the event surface exactly. A gap closure that a long step would
//! straddle (in and out again within the step) is caught from the guard's minimum on the
//! series, or from the cubic Hermite interpolant of the gap over a Runge-Kutta step. Impact
//! losses are always accumulated; work in and friction dissipation too when the energy ledger
//! is kept ([`Plant::keep_energy_ledger`], for checking the energy balance). The ledger never
//! sets a step: the error control looks at the motion only, so a plant with the ledger
//! moves exactly as one without (the emulated drive keeps none: a quarter of the physics).
//!
//! Geometry: the gap coordinate is `d = K_G q_L - q_M`, |d| <= beta. The face at `d = -beta`
//! ([`Side::Positive`]) is where the motor drives the load in the positive direction (seed
//! eq. 4: contact with qdot_M > 0 at d = -beta); the face at `d = +beta` drives it negative.

use serde::{Deserialize, Serialize};

use crate::params::{BacklashMode, Partition, PlantParams, VelocityRegime};

/// Which face of the gap is in contact.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize, schemars::JsonSchema)]
pub enum Side {
    /// d = -beta: the motor pushes the load in the positive direction.
    Positive,
    /// d = +beta: the motor pushes the load in the negative direction.
    Negative,
}

impl Side {
    /// For plots: +1 positive, -1 negative (0 is no contact, in [`Truth::side_code`]).
    pub fn code(self) -> i8 {
        match self {
            Self::Positive => 1,
            Self::Negative => -1,
        }
    }

    fn sign(self) -> f64 {
        match self {
            Self::Positive => 1.0,
            Self::Negative => -1.0,
        }
    }
}

/// Optional load-side friction (not in the paper: default zero).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct LoadFriction {
    /// Coulomb friction on the load [Nm, load side].
    pub f_c_nm: f64,
    /// Viscous friction on the load [Nm s/rad, load side].
    pub f_v_nm_s_per_rad: f64,
}

/// How the smooth motion between events is integrated.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// The state's Taylor series to order 16 from the model's own equations, the step from
    /// its last coefficients (`rel_tol`, `abs_tol`, `max_step_s`), events located on the
    /// series (the default).
    Taylor,
    /// Dormand-Prince 5(4) with error control (`rel_tol`, `abs_tol`, `max_step_s`).
    Adaptive,
    /// Classical RK4 at the fixed `step_s`: the reference the adaptive method is checked
    /// against, and what this emulator used before it had one.
    Rk4,
}

/// Integrator settings.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IntegratorConfig {
    /// Taylor (the default), Dormand-Prince or fixed-step RK4.
    pub method: Method,
    /// RK4 step \[s\] (method `rk4` only).
    pub step_s: f64,
    /// Relative tolerance of the adaptive step's local error, per component of the motion
    /// (the positions and velocities). The default keeps the energy balance of the paper's
    /// 10 s closed-loop experiments within 1e-9 relative (see the tests).
    pub rel_tol: f64,
    /// Absolute tolerance of the adaptive step's local error [rad, rad/s].
    pub abs_tol: f64,
    /// Longest adaptive step \[s\].
    pub max_step_s: f64,
}

impl Default for IntegratorConfig {
    fn default() -> Self {
        Self {
            method: Method::Taylor,
            step_s: 1e-4,
            rel_tol: 5e-12,
            abs_tol: 5e-12,
            max_step_s: 1e-2,
        }
    }
}

impl IntegratorConfig {
    /// Checks the values; the message names the key (under `prefix`) and the value.
    pub fn validate(&self, prefix: &str) -> Result<(), String> {
        let in_range = |key: &str, v: f64, lo: f64, hi: f64| {
            if v.is_finite() && v > lo && v <= hi {
                Ok(())
            } else {
                Err(format!("{prefix}.{key} = {v}: must be in ({lo}, {hi}]"))
            }
        };
        in_range("step_s", self.step_s, 0.0, 1e-2)?;
        in_range("rel_tol", self.rel_tol, 0.0, 1e-3)?;
        in_range("abs_tol", self.abs_tol, 0.0, 1e-3)?;
        in_range("max_step_s", self.max_step_s, 0.0, 1.0)
    }
}

/// What happened at an event.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize, schemars::JsonSchema)]
pub enum EventKind {
    /// The motor (or, in contact, motor and load) stopped and stuck: |torque| <= static limit.
    Stick,
    /// The motor velocity crossed zero and the motor kept moving (torque above the limit).
    Reversal,
    /// A stuck motor broke away.
    Breakaway,
    /// The gap closed: plastic impact, then contact.
    Impact,
    /// The contact force would have changed sign: the load leaves the motor.
    Separation,
    /// The load came to rest in the gap (load Coulomb friction only).
    LoadStop,
}

/// The full truth of the plant at one instant.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, schemars::JsonSchema)]
pub struct Truth {
    /// Simulation time \[s\].
    pub t_s: f64,
    /// Motor position \[rad\].
    pub q_m: f64,
    /// Motor velocity \[rad/s\].
    pub qdot_m: f64,
    /// Load position \[rad\].
    pub q_l: f64,
    /// Load velocity \[rad/s\].
    pub qdot_l: f64,
    /// Gap coordinate d = K_G q_L - q_M \[rad\].
    pub gap_rad: f64,
    /// Backlash or contact.
    pub mode: BacklashMode,
    /// `mode` as a number: 0 backlash, 1 contact.
    pub mode_code: u8,
    /// The face in contact (contact mode only).
    pub side: Option<Side>,
    /// `side` as a number: +1 positive, -1 negative, 0 none (backlash).
    pub side_code: i8,
    /// The motor is stuck (velocity exactly 0, friction balancing the torque).
    pub stuck: bool,
    /// Motor torque applied \[Nm\].
    pub torque_nm: f64,
    /// Motor friction torque \[Nm\] (while stuck: the part of the torque it balances).
    pub friction_nm: f64,
    /// Below or above qdot_Msw.
    pub regime: VelocityRegime,
    /// `regime` as a number: 0 low, 1 high.
    pub regime_code: u8,
    /// The paper's partition of this state.
    pub partition: Partition,
    /// `partition` as a number: 0 BM-low, 1 BM-high, 2 CM-low, 3 CM-high.
    pub partition_code: u8,
}

/// One located event and the state right after it.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, schemars::JsonSchema)]
pub struct Event {
    /// What happened.
    pub kind: EventKind,
    /// `kind` as a number: 0 stick, 1 reversal, 2 breakaway, 3 impact, 4 separation,
    /// 5 load stop.
    pub kind_code: u8,
    /// The state after it.
    pub truth: Truth,
}

/// Accumulated energy terms since the start \[J\].
#[derive(Clone, Copy, Debug, PartialEq, Default, Serialize)]
pub struct EnergyLedger {
    /// Work done by the motor torque, integral of tau qdot_M.
    pub work_in: f64,
    /// Dissipated by motor and load friction.
    pub friction_loss: f64,
    /// Lost in plastic impacts.
    pub impact_loss: f64,
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Mode {
    Backlash,
    Contact(Side),
}

/// Penetration past a face before an impact registers \[rad\].
const GAP_TOLERANCE_RAD: f64 = 1e-12;
/// Events at (nearly) the same instant before the step is taken without event handling.
const MAX_ZERO_PROGRESS_EVENTS: u32 = 64;
/// The adaptive step never goes below this \[s\] (it takes the step then, error or not).
const MIN_STEP_S: f64 = 1e-12;
/// Width of the time bracket at which an event counts as located \[s\] (the resolution of
/// the time itself after a minute is 7e-15 s).
const LOCATE_TOL_S: f64 = 1e-14;

/// A guard's crossing bracketed in time (or step fraction): `g(lo) > 0 >= g(hi)`, narrowed
/// by regula falsi with the Illinois modification (an end kept twice running has its value
/// halved, so the secant cannot stall against it). Both integrators' event location uses
/// it.
#[derive(Clone, Copy, Debug)]
struct Bracket {
    lo: f64,
    glo: f64,
    hi: f64,
    ghi: f64,
    /// The end kept by the last narrowing: 1 `hi`, -1 `lo`, 0 none yet.
    kept: i8,
}

impl Bracket {
    fn new(lo: f64, glo: f64, hi: f64, ghi: f64) -> Self {
        Self {
            lo,
            glo,
            hi,
            ghi,
            kept: 0,
        }
    }

    /// No wider than `tol`, or `hi` exactly on the root.
    fn done(&self, tol: f64) -> bool {
        self.hi - self.lo <= tol || self.ghi == 0.0
    }

    /// Strictly inside the bracket.
    fn inside(&self, s: f64) -> bool {
        s > self.lo && s < self.hi
    }

    fn midpoint(&self) -> f64 {
        0.5 * (self.lo + self.hi)
    }

    /// The secant's root (not necessarily inside: see `inside`).
    fn secant(&self) -> f64 {
        (self.lo * self.ghi - self.hi * self.glo) / (self.ghi - self.glo)
    }

    /// Narrowed by the guard's value `g` at `s`; true when `s` became the triggered end.
    fn narrow(&mut self, s: f64, g: f64) -> bool {
        if g > 0.0 {
            (self.lo, self.glo) = (s, g);
            if self.kept == 1 {
                self.ghi *= 0.5;
            }
            self.kept = 1;
            false
        } else {
            (self.hi, self.ghi) = (s, g);
            if self.kept == -1 {
                self.glo *= 0.5;
            }
            self.kept = -1;
            true
        }
    }
}

/// Dormand-Prince 5(4): the stage coefficients a_ij (rows 2..6), the fifth-order weights b
/// and the error weights b - b* (seven, the last for the first-same-as-last stage).
const DP_A: [[f64; 5]; 5] = [
    [1.0 / 5.0, 0.0, 0.0, 0.0, 0.0],
    [3.0 / 40.0, 9.0 / 40.0, 0.0, 0.0, 0.0],
    [44.0 / 45.0, -56.0 / 15.0, 32.0 / 9.0, 0.0, 0.0],
    [
        19372.0 / 6561.0,
        -25360.0 / 2187.0,
        64448.0 / 6561.0,
        -212.0 / 729.0,
        0.0,
    ],
    [
        9017.0 / 3168.0,
        -355.0 / 33.0,
        46732.0 / 5247.0,
        49.0 / 176.0,
        -5103.0 / 18656.0,
    ],
];
const DP_B: [f64; 6] = [
    35.0 / 384.0,
    0.0,
    500.0 / 1113.0,
    125.0 / 192.0,
    -2187.0 / 6784.0,
    11.0 / 84.0,
];
const DP_E: [f64; 7] = [
    71.0 / 57600.0,
    0.0,
    -71.0 / 16695.0,
    71.0 / 1920.0,
    -17253.0 / 339200.0,
    22.0 / 525.0,
    -1.0 / 40.0,
];

fn axpy(y: &Y, a: f64, x: &Y) -> Y {
    let mut o = *y;
    for i in 0..6 {
        o[i] += a * x[i];
    }
    o
}

/// Indices into the integrated vector.
const QM: usize = 0;
const WM: usize = 1;
const QL: usize = 2;
const WL: usize = 3;
const WORK: usize = 4;
const FRICTION: usize = 5;
/// The components before it are the motion, the only ones the error control looks at (the
/// energy ledger's follow it).
const MOTION: usize = WORK;
type Y = [f64; 6];

/// The plant. Construct with [`Plant::new`], set the torque, advance.
#[derive(Clone, Debug)]
pub struct Plant {
    p: PlantParams,
    load: LoadFriction,
    integrator: IntegratorConfig,
    /// The step the error control proposes next (adaptive), or the fixed step (RK4).
    h: f64,
    /// f(y) at the current state while nothing discrete changed since the last accepted
    /// adaptive step (the pair's first-same-as-last stage), else `None`.
    k1: Option<Y>,
    t: f64,
    y: Y,
    mode: Mode,
    /// Motor (or combined body) stuck.
    stuck: bool,
    /// Load at rest in the gap (only with load Coulomb friction).
    load_stopped: bool,
    /// Direction of sliding of the motor (or combined body), fixed between events.
    dir: f64,
    /// Direction of the load in the gap while it coasts.
    load_dir: f64,
    torque: f64,
    impact_loss: f64,
    /// Work in and friction dissipation accumulated (`WORK`, `FRICTION`).
    ledger: bool,
    events: Vec<Event>,
    zero_progress: u32,
}

/// A starting state other than rest (tests, or a config's initial condition).
#[derive(Clone, Copy, Debug, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct InitialState {
    /// Motor position \[rad\].
    pub q_m: f64,
    /// Motor velocity \[rad/s\].
    pub qdot_m: f64,
    /// Load position \[rad\]; the gap K_G q_L - q_M must be within +-beta.
    pub q_l: f64,
    /// Load velocity \[rad/s\] (must equal qdot_m / K_G when in contact).
    pub qdot_l: f64,
    /// Start in contact on this face.
    pub contact: Option<Side>,
}

impl Plant {
    /// At rest, positions zero, the gap centred (the paper's initial condition).
    pub fn new(p: PlantParams, load: LoadFriction, integrator: IntegratorConfig) -> Self {
        Self {
            p,
            load,
            integrator,
            h: match integrator.method {
                Method::Adaptive | Method::Taylor => integrator.max_step_s.min(1e-4),
                Method::Rk4 => integrator.step_s,
            },
            k1: None,
            t: 0.0,
            y: [0.0; 6],
            mode: Mode::Backlash,
            stuck: true,
            load_stopped: true,
            dir: 0.0,
            load_dir: 0.0,
            torque: 0.0,
            impact_loss: 0.0,
            ledger: false,
            events: Vec::with_capacity(16),
            zero_progress: 0,
        }
    }

    /// Starts from `s` instead of rest. The gap is clamped to +-beta and, in contact, the
    /// load velocity is set from the motor's.
    pub fn with_initial(
        p: PlantParams,
        load: LoadFriction,
        integrator: IntegratorConfig,
        s: InitialState,
    ) -> Self {
        let mut plant = Self::new(p, load, integrator);
        let beta = p.backlash_rad;
        plant.y[QM] = s.q_m;
        plant.y[WM] = s.qdot_m;
        plant.y[WL] = s.qdot_l;
        let d = (p.gear_ratio * s.q_l - s.q_m).clamp(-beta, beta);
        plant.mode = match s.contact {
            Some(side) => {
                plant.y[WL] = s.qdot_m / p.gear_ratio;
                let d = if side == Side::Positive { -beta } else { beta };
                plant.y[QL] = (s.q_m + d) / p.gear_ratio;
                Mode::Contact(side)
            }
            None => {
                plant.y[QL] = (s.q_m + d) / p.gear_ratio;
                Mode::Backlash
            }
        };
        plant.stuck = s.qdot_m == 0.0;
        plant.dir = s.qdot_m.signum() * f64::from(u8::from(s.qdot_m != 0.0));
        plant.load_stopped = plant.y[WL] == 0.0 && plant.mode == Mode::Backlash;
        plant.load_dir = plant.y[WL].signum() * f64::from(u8::from(plant.y[WL] != 0.0));
        plant
    }

    /// The parameters.
    pub fn params(&self) -> &PlantParams {
        &self.p
    }

    /// Simulation time \[s\].
    pub fn time(&self) -> f64 {
        self.t
    }

    /// The torque held from now on \[Nm\]. A stuck motor breaks away here if the torque
    /// exceeds the static limit in its direction.
    pub fn set_torque(&mut self, torque_nm: f64) {
        self.k1 = None;
        self.torque = if torque_nm.is_finite() {
            torque_nm
        } else {
            0.0
        };
        if self.stuck {
            self.try_breakaway();
        } else {
            self.resolve_contact();
        }
    }

    /// The torque currently held \[Nm\].
    pub fn torque(&self) -> f64 {
        self.torque
    }

    /// Integrates to time `t` under the held torque. Events found on the way are
    /// appended to [`Plant::events`]; `t` before the current time does nothing.
    pub fn advance_to(&mut self, t: f64) {
        while self.t < t {
            let remaining = t - self.t;
            if self.stuck && (self.mode != Mode::Backlash || self.load_stopped) {
                // Nothing moves until the torque changes: time passes.
                self.t = t;
                return;
            }
            if self.stuck && self.load.f_c_nm == 0.0 && self.load.f_v_nm_s_per_rad == 0.0 {
                // The motor stuck, the load coasting freely across the gap: closed form.
                self.coast(remaining);
                continue;
            }
            let h = match self.integrator.method {
                Method::Taylor => {
                    self.taylor_step(remaining.min(self.integrator.max_step_s));
                    continue;
                }
                Method::Adaptive => self.h.min(self.integrator.max_step_s),
                Method::Rk4 => self.integrator.step_s,
            };
            let dt = remaining.min(h);
            // The last sliver of a period is merged into the step rather than taken alone.
            let dt = if remaining - dt < 1e-12 {
                remaining
            } else {
                dt
            };
            self.step(dt);
        }
    }

    /// The motor stuck, the load in the gap at constant velocity: advances up to `dt`, or
    /// to the impact on the face it moves towards if that comes first.
    fn coast(&mut self, dt: f64) {
        let (kg, beta) = (self.p.gear_ratio, self.p.backlash_rad);
        let d0 = kg * self.y[QL] - self.y[QM];
        let rate = kg * self.y[WL];
        if rate == 0.0 {
            self.t += dt;
            return;
        }
        // The face the gap coordinate moves towards, and the time to reach it.
        let (face, low) = if rate > 0.0 {
            (beta, false)
        } else {
            (-beta, true)
        };
        let to_face = (face - d0) / rate;
        if to_face > dt {
            self.y[QL] += self.y[WL] * dt;
            self.t += dt;
            return;
        }
        let tau = to_face.max(0.0);
        self.y[QL] = (self.y[QM] + face) / kg;
        self.t += tau;
        self.handle(EventKind::Impact, low);
    }

    /// Events since the last [`Plant::take_events`] (a reused buffer: no allocation in
    /// steady state).
    pub fn events(&self) -> &[Event] {
        &self.events
    }

    /// Clears the event buffer.
    pub fn take_events(&mut self) {
        self.events.clear();
    }

    /// Accumulates the work done by the torque and the friction dissipated from now on
    /// (call it before the first advance for the whole run's balance), or stops. The
    /// motion is the same either way.
    pub fn keep_energy_ledger(&mut self, keep: bool) {
        self.ledger = keep;
    }

    /// The energy terms so far, if the ledger is kept ([`Plant::keep_energy_ledger`]).
    pub fn energy(&self) -> Option<EnergyLedger> {
        self.ledger.then(|| EnergyLedger {
            work_in: self.y[WORK],
            friction_loss: self.y[FRICTION],
            impact_loss: self.impact_loss,
        })
    }

    /// Kinetic energy now \[J\].
    pub fn kinetic_energy(&self) -> f64 {
        0.5 * self.p.j_m_kgm2 * self.y[WM].powi(2) + 0.5 * self.p.j_l_kgm2 * self.y[WL].powi(2)
    }

    /// The full truth now.
    pub fn truth(&self) -> Truth {
        let (qm, wm, ql, wl) = (self.y[QM], self.y[WM], self.y[QL], self.y[WL]);
        let friction = if self.stuck {
            self.stuck_friction()
        } else {
            self.motor_friction(wm)
        };
        let regime = if wm.abs() <= self.p.linearised_friction().qdot_sw {
            VelocityRegime::Low
        } else {
            VelocityRegime::High
        };
        let (mode, side) = match self.mode {
            Mode::Backlash => (BacklashMode::Backlash, None),
            Mode::Contact(s) => (BacklashMode::Contact, Some(s)),
        };
        Truth {
            t_s: self.t,
            q_m: qm,
            qdot_m: wm,
            q_l: ql,
            qdot_l: wl,
            gap_rad: self.p.gear_ratio * ql - qm,
            mode,
            mode_code: mode.code(),
            side,
            side_code: side.map_or(0, Side::code),
            stuck: self.stuck,
            torque_nm: self.torque,
            friction_nm: friction,
            regime,
            regime_code: regime.code(),
            partition: Partition::of(mode, regime),
            partition_code: Partition::of(mode, regime).code(),
        }
    }

    // ---- friction ---------------------------------------------------------------------

    /// Motor friction while sliding in `self.dir` (seed eq. 1, moving branch). |w| is
    /// written `dir w`: the same while the motor slides in `dir` (until the stick guard
    /// fires at w = 0), and smooth across zero, so a trial stage that overshoots the stop
    /// does not see a kink (which would wreck the step's error estimate).
    fn motor_friction(&self, w: f64) -> f64 {
        if self.dir == 0.0 {
            return 0.0;
        }
        let p = &self.p;
        (p.f_c_nm + (p.f_s_nm - p.f_c_nm) * (-(self.dir * w) / p.qdot_s_rad_per_s).exp()) * self.dir
            + p.f_v_nm_s_per_rad * w
    }

    /// Load friction (load side) while the load moves in `dir`.
    fn load_friction(&self, w_l: f64, dir: f64) -> f64 {
        self.load.f_c_nm * dir + self.load.f_v_nm_s_per_rad * w_l
    }

    /// While stuck, friction balances the torque (it can, or we would not be stuck).
    fn stuck_friction(&self) -> f64 {
        self.torque
    }

    /// Static limit for a breakaway in direction `dir` from the current mode.
    fn static_limit(&self, dir: f64) -> f64 {
        match self.mode {
            Mode::Contact(s) if dir == s.sign() => {
                self.p.f_s_nm + self.load.f_c_nm / self.p.gear_ratio
            }
            _ => self.p.f_s_nm,
        }
    }

    // ---- dynamics ---------------------------------------------------------------------

    fn derivative(&self, y: &Y) -> Y {
        let p = &self.p;
        let mut d = [0.0; 6];
        match self.mode {
            Mode::Backlash => {
                if !self.stuck {
                    let f = self.motor_friction(y[WM]);
                    d[QM] = y[WM];
                    d[WM] = (self.torque - f) / p.j_m_kgm2;
                    d[WORK] = self.torque * y[WM];
                    d[FRICTION] = f * y[WM];
                }
                if !self.load_stopped {
                    let fl = self.load_friction(y[WL], self.load_dir);
                    d[QL] = y[WL];
                    d[WL] = -fl / p.j_l_kgm2;
                    d[FRICTION] += fl * y[WL];
                }
            }
            Mode::Contact(_) => {
                if !self.stuck {
                    let (f, fl) = (
                        self.motor_friction(y[WM]),
                        self.load_friction(y[WL], self.dir),
                    );
                    let a = (self.torque - f - fl / p.gear_ratio) / p.j_contact();
                    d[QM] = y[WM];
                    d[WM] = a;
                    d[QL] = y[WL];
                    d[WL] = a / p.gear_ratio;
                    d[WORK] = self.torque * y[WM];
                    d[FRICTION] = f * y[WM] + fl * y[WL];
                }
            }
        }
        if !self.ledger {
            (d[WORK], d[FRICTION]) = (0.0, 0.0);
        }
        d
    }

    fn rk4(&self, y: &Y, k1: &Y, h: f64) -> Y {
        let k2 = self.derivative(&axpy(y, h / 2.0, k1));
        let k3 = self.derivative(&axpy(y, h / 2.0, &k2));
        let k4 = self.derivative(&axpy(y, h, &k3));
        let mut o = *y;
        for i in 0..6 {
            o[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
        }
        o
    }

    /// One Dormand-Prince 5(4) step from `y` (with `k1 = f(y)`): the fifth-order solution,
    /// the embedded error estimate, and f at the solution (the next step's first stage).
    fn dopri(&self, y: &Y, k1: &Y, h: f64) -> (Y, Y, Y) {
        let [a2, a3, a4, a5, a6] = DP_A;
        let mut s = [0.0; 6];
        for i in 0..6 {
            s[i] = y[i] + h * a2[0] * k1[i];
        }
        let k2 = self.derivative(&s);
        for i in 0..6 {
            s[i] = y[i] + h * (a3[0] * k1[i] + a3[1] * k2[i]);
        }
        let k3 = self.derivative(&s);
        for i in 0..6 {
            s[i] = y[i] + h * (a4[0] * k1[i] + a4[1] * k2[i] + a4[2] * k3[i]);
        }
        let k4 = self.derivative(&s);
        for i in 0..6 {
            s[i] = y[i] + h * (a5[0] * k1[i] + a5[1] * k2[i] + a5[2] * k3[i] + a5[3] * k4[i]);
        }
        let k5 = self.derivative(&s);
        for i in 0..6 {
            s[i] = y[i]
                + h * (a6[0] * k1[i]
                    + a6[1] * k2[i]
                    + a6[2] * k3[i]
                    + a6[3] * k4[i]
                    + a6[4] * k5[i]);
        }
        let k6 = self.derivative(&s);
        let mut y1 = [0.0; 6];
        for i in 0..6 {
            // b_2 = 0.
            y1[i] = y[i]
                + h * (DP_B[0] * k1[i]
                    + DP_B[2] * k3[i]
                    + DP_B[3] * k4[i]
                    + DP_B[4] * k5[i]
                    + DP_B[5] * k6[i]);
        }
        let k7 = self.derivative(&y1);
        let mut err = [0.0; 6];
        for i in 0..6 {
            err[i] = h
                * (DP_E[0] * k1[i]
                    + DP_E[2] * k3[i]
                    + DP_E[3] * k4[i]
                    + DP_E[4] * k5[i]
                    + DP_E[5] * k6[i]
                    + DP_E[6] * k7[i]);
        }
        (y1, err, k7)
    }

    /// The state a step of `h` from `y` (with `k1 = f(y)`) reaches, by the configured method.
    fn trial(&self, y: &Y, k1: &Y, h: f64) -> Y {
        match self.integrator.method {
            Method::Adaptive | Method::Taylor => self.dopri(y, k1, h).0,
            Method::Rk4 => self.rk4(y, k1, h),
        }
    }

    /// Contact force in motor-side units, positive when the motor pushes the load in the
    /// positive direction (eq. 3 solved for the transmitted torque).
    fn contact_force(&self, y: &Y) -> f64 {
        let p = &self.p;
        let fl = self.load_friction(y[WL], self.dir);
        let a = (self.torque - self.motor_friction(y[WM]) - fl / p.gear_ratio) / p.j_contact();
        (p.j_l_kgm2 * a / p.gear_ratio + fl) / p.gear_ratio
    }

    /// Event functions: positive while nothing happens, crossing zero at the event.
    fn guards(&self, y: &Y) -> [(EventKind, f64); 4] {
        let off = (EventKind::Stick, f64::INFINITY);
        let d = self.p.gear_ratio * y[QL] - y[QM];
        // A face registers only past 1e-12 rad of penetration, so a face just left (and
        // snapped onto exactly) cannot re-trigger on rounding.
        let beta = self.p.backlash_rad + GAP_TOLERANCE_RAD;
        match self.mode {
            Mode::Backlash => [
                if self.stuck {
                    off
                } else {
                    (EventKind::Stick, y[WM] * self.dir)
                },
                (EventKind::Impact, d + beta),
                (EventKind::Impact, beta - d),
                if self.load_stopped || self.load.f_c_nm == 0.0 {
                    off
                } else {
                    (EventKind::LoadStop, y[WL] * self.load_dir)
                },
            ],
            Mode::Contact(s) => [
                if self.stuck {
                    off
                } else {
                    (EventKind::Stick, y[WM] * self.dir)
                },
                if self.stuck {
                    off
                } else {
                    (EventKind::Separation, self.contact_force(y) * s.sign())
                },
                off,
                off,
            ],
        }
    }

    /// One step of at most `dt`: shorter if the error control rejects it, or up to the
    /// first event in it.
    fn step(&mut self, dt: f64) {
        let y0 = self.y;
        let k1 = self.k1.take().unwrap_or_else(|| self.derivative(&y0));
        let (h, y1, k7) = match self.integrator.method {
            Method::Rk4 => (dt, self.rk4(&y0, &k1, dt), None),
            Method::Adaptive | Method::Taylor => {
                let (h, y1, k7) = self.adaptive(&y0, &k1, dt);
                (h, y1, Some(k7))
            }
        };
        let g0 = self.guards(&y0);
        match self.first_event(&y0, &k1, &y1, h, &g0) {
            None => {
                self.y = y1;
                self.t += h;
                self.k1 = k7;
            }
            Some((frac, _))
                if frac * h < 1e-15 && self.zero_progress >= MAX_ZERO_PROGRESS_EVENTS =>
            {
                // Zeno guard: events keep firing without time passing; take the step.
                self.zero_progress = 0;
                self.y = y1;
                self.t += h;
                self.k1 = k7;
            }
            Some((frac, i)) => {
                self.zero_progress = if frac * h < 1e-15 {
                    self.zero_progress + 1
                } else {
                    0
                };
                self.y = self.trial(&y0, &k1, frac * h);
                self.t += frac * h;
                let kind = g0[i].0;
                let gap_low_face = i == 1;
                self.handle(kind, gap_low_face);
            }
        }
    }

    /// The Dormand-Prince step from `y0` of at most `dt` the error control accepts (aimed
    /// just past the motor's stop where it would overshoot it): its length, the state at
    /// its end and the derivative there; the next step's proposal goes into `self.h`.
    #[inline]
    fn adaptive(&mut self, y0: &Y, k1: &Y, dt: f64) -> (f64, Y, Y) {
        let (mut h, mut rejected, mut landed) = (dt, false, false);
        loop {
            let (y1, err, k7) = self.dopri(y0, k1, h);
            if !landed && !self.stuck && y1[WM] * self.dir < 0.0 {
                // The step overshoots the motor's stop. Past it the friction branch
                // is not the physics (and its exponential grows fast), so rather
                // than let the error control creep up to the stop, aim just past
                // it: under the deceleration at the start (which only grows as the
                // Stribeck term rises towards the stop) it comes within w0 / a0.
                let (w0, a0) = (y0[WM] * self.dir, k1[WM] * self.dir);
                let to_stop = 1.05 * w0 / -a0;
                landed = true;
                if w0 > 0.0 && a0 < 0.0 && to_stop < h {
                    h = to_stop.max(MIN_STEP_S);
                    continue;
                }
            }
            let e = self.error_norm(y0, &y1, &err);
            // The usual controller: safety 0.9, growth within [0.2, 5]; a step
            // that produced a non-finite state shrinks by the most.
            let factor = if e == 0.0 {
                5.0
            } else if e.is_finite() {
                (0.9 * e.powf(-0.2)).clamp(0.2, 5.0)
            } else {
                0.2
            };
            if e <= 1.0 || h <= MIN_STEP_S {
                let proposed = h * factor;
                self.h = if rejected {
                    proposed.min(h)
                } else if h < self.h {
                    // Cut short by the period's end: that says nothing against
                    // the step the error control had proposed.
                    self.h.max(proposed)
                } else {
                    proposed
                };
                return (h, y1, k7);
            }
            rejected = true;
            h = (h * factor).max(MIN_STEP_S);
        }
    }

    /// The step's error in units of the tolerance: the largest over the motion states
    /// (NaN counts as the largest).
    #[inline]
    fn error_norm(&self, y0: &Y, y1: &Y, err: &Y) -> f64 {
        let tol = &self.integrator;
        let mut e = 0.0f64;
        for i in 0..MOTION {
            let scale = tol.abs_tol + tol.rel_tol * y0[i].abs().max(y1[i].abs());
            let ei = err[i].abs() / scale;
            if ei > e || ei.is_nan() {
                e = ei;
            }
        }
        e
    }

    /// The earliest guard the step from `y0` to `y1` (of length `h`) triggers: the step
    /// fraction it is located at, and the guard's index.
    #[inline]
    fn first_event(
        &self,
        y0: &Y,
        k1: &Y,
        y1: &Y,
        h: f64,
        g0: &[(EventKind, f64); 4],
    ) -> Option<(f64, usize)> {
        let g1 = self.guards(y1);
        let mut first: Option<(f64, usize)> = None;
        for i in 0..g1.len() {
            let (hi, ghi) = if g1[i].1 < 0.0 || (g0[i].1 > 0.0 && g1[i].1 == 0.0) {
                (1.0, g1[i].1)
            } else if let Some(s) = self.grazing(i, y0, y1, h) {
                // In and out again within the step: the interpolant's excursion past the
                // face, confirmed by a real step to it.
                let g = self.guards(&self.trial(y0, k1, s * h))[i].1;
                if g > 0.0 {
                    continue;
                }
                (s, g)
            } else {
                continue;
            };
            if first.is_some_and(|(t, _)| t <= 0.0) {
                break;
            }
            let hi = self.locate(y0, k1, h, i, g0[i].1, hi, ghi);
            if first.is_none_or(|(t, _)| hi < t) {
                first = Some((hi, i));
            }
        }
        first
    }

    /// For the gap guards in backlash mode: the step fraction at which the cubic Hermite
    /// interpolant of the gap over the step (ends and slopes from `y0`, `y1`) goes furthest
    /// past the face, if it does while both ends are inside. Constant relative acceleration
    /// is represented exactly, so a face the step jumps in and out of is not missed.
    fn grazing(&self, i: usize, y0: &Y, y1: &Y, h: f64) -> Option<f64> {
        if self.mode != Mode::Backlash || !(i == 1 || i == 2) {
            return None;
        }
        let kg = self.p.gear_ratio;
        let (d0, d1) = (kg * y0[QL] - y0[QM], kg * y1[QL] - y1[QM]);
        let (m0, m1) = (h * (kg * y0[WL] - y0[WM]), h * (kg * y1[WL] - y1[WM]));
        // p'(s) = a s^2 + b s + c for p(s) = h00 d0 + h10 m0 + h01 d1 + h11 m1.
        let (a, b, c) = (
            6.0 * (d0 - d1) + 3.0 * (m0 + m1),
            -6.0 * (d0 - d1) - 4.0 * m0 - 2.0 * m1,
            m0,
        );
        let p = |s: f64| {
            let (s2, s3) = (s * s, s * s * s);
            (2.0 * s3 - 3.0 * s2 + 1.0) * d0
                + (s3 - 2.0 * s2 + s) * m0
                + (-2.0 * s3 + 3.0 * s2) * d1
                + (s3 - s2) * m1
        };
        let beta = self.p.backlash_rad + GAP_TOLERANCE_RAD;
        let past = |s: f64| {
            if i == 1 {
                p(s) + beta < 0.0
            } else {
                beta - p(s) < 0.0
            }
        };
        let mut roots = [f64::NAN; 2];
        if a.abs() < 1e-300 {
            if b != 0.0 {
                roots[0] = -c / b;
            }
        } else {
            let disc = b * b - 4.0 * a * c;
            if disc >= 0.0 {
                let q = -0.5 * (b + b.signum() * disc.sqrt());
                roots = [q / a, if q != 0.0 { c / q } else { f64::NAN }];
            }
        }
        roots
            .into_iter()
            .filter(|s| *s > 0.0 && *s < 1.0 && past(*s))
            .min_by(f64::total_cmp)
    }

    /// The time derivative of guard `i` at state `y` with `f = f(y)`, where it has a
    /// simple one (all but the contact force's).
    fn guard_rate(&self, i: usize, f: &Y) -> Option<f64> {
        match (self.mode, i) {
            (_, 0) => Some(f[WM] * self.dir),
            (Mode::Backlash, 1) => Some(self.p.gear_ratio * f[QL] - f[QM]),
            (Mode::Backlash, 2) => Some(f[QM] - self.p.gear_ratio * f[QL]),
            (Mode::Backlash, 3) => Some(f[WL] * self.load_dir),
            _ => None,
        }
    }

    /// The step fraction in (0, `hi`] at which guard `i` reaches zero (`g0` its value at the
    /// start, > 0 unless the event is already due; `ghi` at `hi`, <= 0): Newton's method on
    /// the guard along the trial step where the guard's rate is known, else a regula
    /// falsi with the Illinois modification, both kept inside the bracket, with bisection
    /// where they would leave it. The fraction returned is on the triggered side
    /// (guard <= 0), within 1e-14 s of the crossing.
    #[allow(clippy::too_many_arguments)]
    fn locate(&self, y0: &Y, k1: &Y, h: f64, i: usize, g0: f64, hi: f64, ghi: f64) -> f64 {
        if g0 <= 0.0 {
            return 0.0;
        }
        if ghi > 0.0 {
            // The end was triggered by equality to zero from a positive start.
            return hi;
        }
        let tol = LOCATE_TOL_S / h;
        let mut b = Bracket::new(0.0, g0, hi, ghi);
        let mut s = b.secant();
        let mut closing = false;
        for _ in 0..100 {
            if b.done(tol) {
                break;
            }
            if !b.inside(s) {
                s = b.midpoint();
            }
            let (y, f) = self.trial_with_rate(y0, k1, s * h);
            let g = self.guards(&y)[i].1;
            let newton = self
                .guard_rate(i, &f)
                .filter(|r| *r < 0.0)
                .map(|r| s - g / (r * h));
            let converged = newton.is_some_and(|n| (n - s).abs() <= tol);
            if b.narrow(s, g) && (closing || converged) {
                // On the triggered side, within the tolerance of the root.
                break;
            }
            closing = false;
            s = match newton {
                Some(next) if b.inside(next) => {
                    if converged {
                        // Step just past the root, to land on the triggered side.
                        closing = true;
                        next + 0.5 * tol
                    } else {
                        next
                    }
                }
                _ => b.secant(),
            };
        }
        b.hi
    }

    /// A trial step and f at its end.
    fn trial_with_rate(&self, y: &Y, k1: &Y, h: f64) -> (Y, Y) {
        match self.integrator.method {
            Method::Adaptive | Method::Taylor => {
                let (y1, _, k7) = self.dopri(y, k1, h);
                (y1, k7)
            }
            Method::Rk4 => {
                let y1 = self.rk4(y, k1, h);
                (y1, self.derivative(&y1))
            }
        }
    }

    fn push(&mut self, kind: EventKind) {
        let truth = self.truth();
        self.events.push(Event {
            kind,
            kind_code: kind as u8,
            truth,
        });
    }

    fn handle(&mut self, kind: EventKind, gap_low_face: bool) {
        self.k1 = None;
        match kind {
            EventKind::Stick => {
                self.y[WM] = 0.0;
                if self.mode != Mode::Backlash {
                    self.y[WL] = 0.0;
                }
                let dir = if self.torque > 0.0 { 1.0 } else { -1.0 };
                if self.torque.abs() <= self.static_limit(dir) {
                    self.stuck = true;
                    self.dir = 0.0;
                    self.push(EventKind::Stick);
                } else {
                    self.dir = dir;
                    self.push(EventKind::Reversal);
                    self.resolve_contact();
                }
            }
            EventKind::Impact => {
                let (side, beta) = if gap_low_face {
                    (Side::Positive, -self.p.backlash_rad)
                } else {
                    (Side::Negative, self.p.backlash_rad)
                };
                // Snap onto the face, then the plastic impact: momentum conserved on the
                // motor side, J_M w_M + (J_L/K_G) w_L = (J_M + J_L/K_G^2) w.
                self.y[QM] = self.p.gear_ratio * self.y[QL] - beta;
                let ke_before = self.kinetic_energy();
                let w = (self.p.j_m_kgm2 * self.y[WM]
                    + self.p.j_l_kgm2 * self.y[WL] / self.p.gear_ratio)
                    / self.p.j_contact();
                self.y[WM] = w;
                self.y[WL] = w / self.p.gear_ratio;
                self.impact_loss += ke_before - self.kinetic_energy();
                self.mode = Mode::Contact(side);
                self.load_stopped = false;
                if w == 0.0 {
                    self.stuck = true;
                    self.dir = 0.0;
                    self.push(EventKind::Impact);
                    self.try_breakaway();
                } else {
                    self.stuck = false;
                    self.dir = w.signum();
                    self.push(EventKind::Impact);
                    self.resolve_contact();
                }
            }
            EventKind::Separation => self.separate(),
            EventKind::LoadStop => {
                self.y[WL] = 0.0;
                self.load_stopped = true;
                self.load_dir = 0.0;
                self.push(EventKind::LoadStop);
            }
            EventKind::Reversal | EventKind::Breakaway => {}
        }
    }

    fn separate(&mut self) {
        self.mode = Mode::Backlash;
        self.load_stopped = self.y[WL] == 0.0;
        self.load_dir = self.y[WL].signum();
        if self.load_stopped && self.load.f_c_nm == 0.0 {
            // Without load friction the load at rest simply stays; nothing to integrate.
            self.load_dir = 0.0;
        }
        self.push(EventKind::Separation);
    }

    /// In contact and sliding: separate at once if the contact force already has the
    /// wrong sign (e.g. after a reversal, or a torque step away from the face).
    fn resolve_contact(&mut self) {
        if let Mode::Contact(s) = self.mode
            && !self.stuck
            && self.contact_force(&self.y) * s.sign() < 0.0
        {
            self.separate();
        }
    }

    fn try_breakaway(&mut self) {
        let dir = if self.torque > 0.0 { 1.0 } else { -1.0 };
        if self.torque.abs() <= self.static_limit(dir) {
            return;
        }
        self.stuck = false;
        self.dir = dir;
        if let Mode::Contact(s) = self.mode
            && dir != s.sign()
        {
            // Pulling away from the face: the load stays, the motor leaves it.
            self.push(EventKind::Breakaway);
            self.separate();
            return;
        }
        self.push(EventKind::Breakaway);
        self.resolve_contact();
    }
}

mod taylor;

#[cfg(test)]
mod tests;
