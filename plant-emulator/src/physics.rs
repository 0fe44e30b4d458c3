//! The geared load of the seed paper, integrated exactly enough to trust: motor inertia with
//! Stribeck friction and real stiction (seed eq. 1), the inertia-driven backlash model
//! (eqs. 2-4, Nordin & Gutman 2002), plastic impact at gap closure, separation when the
//! contact force would change sign. No I/O, no clock: time is an argument.
//!
//! Between events the state follows a smooth ODE, integrated with classical RK4 at a fixed
//! step. Events (velocity zero crossing, breakaway, gap closure, separation, load stop) are
//! located inside the step by bisection on the RK4 step fraction, to well below a
//! nanosecond, and the state is put on the event surface exactly. Work in, friction
//! dissipation and impact losses are accumulated so the energy balance can be checked.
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

/// Integrator settings.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IntegratorConfig {
    /// RK4 step [s]. The default keeps the energy balance of the paper's 10 s closed-loop
    /// experiments within 1e-6 relative (see the tests).
    pub step_s: f64,
}

impl Default for IntegratorConfig {
    fn default() -> Self {
        Self { step_s: 1e-4 }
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
    /// Simulation time [s].
    pub t_s: f64,
    /// Motor position [rad].
    pub q_m: f64,
    /// Motor velocity [rad/s].
    pub qdot_m: f64,
    /// Load position [rad].
    pub q_l: f64,
    /// Load velocity [rad/s].
    pub qdot_l: f64,
    /// Gap coordinate d = K_G q_L - q_M [rad].
    pub gap_rad: f64,
    /// Backlash or contact.
    pub mode: BacklashMode,
    /// The face in contact (contact mode only).
    pub side: Option<Side>,
    /// The motor is stuck (velocity exactly 0, friction balancing the torque).
    pub stuck: bool,
    /// Motor torque applied [Nm].
    pub torque_nm: f64,
    /// Motor friction torque [Nm] (while stuck: the part of the torque it balances).
    pub friction_nm: f64,
    /// Below or above qdot_Msw.
    pub regime: VelocityRegime,
    /// The paper's partition of this state.
    pub partition: Partition,
}

/// One located event and the state right after it.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, schemars::JsonSchema)]
pub struct Event {
    /// What happened.
    pub kind: EventKind,
    /// The state after it.
    pub truth: Truth,
}

/// Accumulated energy terms since the start [J].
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

/// Penetration past a face before an impact registers [rad].
const GAP_TOLERANCE_RAD: f64 = 1e-12;
/// Events at (nearly) the same instant before the step is taken without event handling.
const MAX_ZERO_PROGRESS_EVENTS: u32 = 64;

/// Indices into the integrated vector.
const QM: usize = 0;
const WM: usize = 1;
const QL: usize = 2;
const WL: usize = 3;
const WORK: usize = 4;
const FRICTION: usize = 5;
type Y = [f64; 6];

/// The plant. Construct with [`Plant::new`], set the torque, advance.
#[derive(Clone, Debug)]
pub struct Plant {
    p: PlantParams,
    load: LoadFriction,
    h: f64,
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
    events: Vec<Event>,
    zero_progress: u32,
}

/// A starting state other than rest (tests, or a config's initial condition).
#[derive(Clone, Copy, Debug, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct InitialState {
    /// Motor position [rad].
    pub q_m: f64,
    /// Motor velocity [rad/s].
    pub qdot_m: f64,
    /// Load position [rad]; the gap K_G q_L - q_M must be within +-beta.
    pub q_l: f64,
    /// Load velocity [rad/s] (must equal qdot_m / K_G when in contact).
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
            h: integrator.step_s,
            t: 0.0,
            y: [0.0; 6],
            mode: Mode::Backlash,
            stuck: true,
            load_stopped: true,
            dir: 0.0,
            load_dir: 0.0,
            torque: 0.0,
            impact_loss: 0.0,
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

    /// Simulation time [s].
    pub fn time(&self) -> f64 {
        self.t
    }

    /// The torque held from now on [Nm]. A stuck motor breaks away here if the torque
    /// exceeds the static limit in its direction.
    pub fn set_torque(&mut self, torque_nm: f64) {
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

    /// The torque currently held [Nm].
    pub fn torque(&self) -> f64 {
        self.torque
    }

    /// Integrates to time `t` under the held torque. Events found on the way are
    /// appended to [`Plant::events`]; `t` before the current time does nothing.
    pub fn advance_to(&mut self, t: f64) {
        while self.t < t {
            let dt = (t - self.t).min(self.h);
            // The last sliver of a period is merged into the step rather than taken alone.
            let dt = if t - self.t - dt < 1e-12 {
                t - self.t
            } else {
                dt
            };
            self.step(dt);
        }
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

    /// The energy terms so far.
    pub fn energy(&self) -> EnergyLedger {
        EnergyLedger {
            work_in: self.y[WORK],
            friction_loss: self.y[FRICTION],
            impact_loss: self.impact_loss,
        }
    }

    /// Kinetic energy now [J].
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
            side,
            stuck: self.stuck,
            torque_nm: self.torque,
            friction_nm: friction,
            regime,
            partition: Partition::of(mode, regime),
        }
    }

    // ---- friction ---------------------------------------------------------------------

    /// Motor friction while sliding in `self.dir` (seed eq. 1, moving branch).
    fn motor_friction(&self, w: f64) -> f64 {
        if self.dir == 0.0 {
            return 0.0;
        }
        let p = &self.p;
        (p.f_c_nm + (p.f_s_nm - p.f_c_nm) * (-w.abs() / p.qdot_s_rad_per_s).exp()) * self.dir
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
        d
    }

    fn rk4(&self, y: &Y, h: f64) -> Y {
        let add = |a: &Y, k: &Y, s: f64| -> Y {
            let mut o = *a;
            for i in 0..6 {
                o[i] += k[i] * s;
            }
            o
        };
        let k1 = self.derivative(y);
        let k2 = self.derivative(&add(y, &k1, h / 2.0));
        let k3 = self.derivative(&add(y, &k2, h / 2.0));
        let k4 = self.derivative(&add(y, &k3, h));
        let mut o = *y;
        for i in 0..6 {
            o[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
        }
        o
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

    fn step(&mut self, dt: f64) {
        if self.stuck && (self.mode != Mode::Backlash || self.load_stopped) {
            // Nothing moves: time passes.
            self.t += dt;
            return;
        }
        let y0 = self.y;
        let y1 = self.rk4(&y0, dt);
        let g0 = self.guards(&y0);
        let g1 = self.guards(&y1);
        // The earliest triggered guard, located by bisection on the step fraction.
        let mut first: Option<(f64, usize)> = None;
        for i in 0..g1.len() {
            let triggered = g1[i].1 < 0.0 || (g0[i].1 > 0.0 && g1[i].1 == 0.0);
            if !triggered {
                continue;
            }
            let (mut lo, mut hi) = (0.0f64, 1.0f64);
            for _ in 0..60 {
                let mid = 0.5 * (lo + hi);
                if self.guards(&self.rk4(&y0, mid * dt))[i].1 > 0.0 {
                    lo = mid
                } else {
                    hi = mid
                }
            }
            if first.is_none_or(|(t, _)| hi < t) {
                first = Some((hi, i));
            }
        }
        match first {
            None => {
                self.y = y1;
                self.t += dt;
            }
            Some((frac, _))
                if frac * dt < 1e-15 && self.zero_progress >= MAX_ZERO_PROGRESS_EVENTS =>
            {
                // Zeno guard: events keep firing without time passing; take the step.
                self.zero_progress = 0;
                self.y = y1;
                self.t += dt;
            }
            Some((frac, i)) => {
                self.zero_progress = if frac * dt < 1e-15 {
                    self.zero_progress + 1
                } else {
                    0
                };
                self.y = self.rk4(&y0, frac * dt);
                self.t += frac * dt;
                let kind = g0[i].0;
                let gap_low_face = i == 1;
                self.handle(kind, gap_low_face);
            }
        }
    }

    fn push(&mut self, kind: EventKind) {
        let truth = self.truth();
        self.events.push(Event { kind, truth });
    }

    fn handle(&mut self, kind: EventKind, gap_low_face: bool) {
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

#[cfg(test)]
mod tests;
