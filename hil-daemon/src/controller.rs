//! The position controller: a plain struct stepped with (measurement, dt).
//!
//! `u_k = K_P e_k + K_I I_k - K_V qdot_M,k - K_U u_{k-1}`, `e = q_ref - q_M` (seed eqs. 27/28;
//! K_U is the delay-state gain of the discrete design, 0 for the paper's law), saturated to
//! +-`torque_limit_nm`. Anti-windup by conditional integration: the integral is not advanced
//! in a cycle whose command saturated in the direction the error would push it further.

use serde::Serialize;

use crate::config::{ReferenceConfig, ReferenceKind};
use crate::design::Gains;

/// What the controller measured this cycle, in SI units.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Measurement {
    /// Motor position \[rad\].
    pub q_m: f64,
    /// Motor velocity \[rad/s\].
    pub qdot_m: f64,
}

/// One controller step, for the cycle record.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, schemars::JsonSchema)]
pub struct ControlOutput {
    /// Reference \[rad\].
    pub reference_rad: f64,
    /// Error q_ref - q_M \[rad\].
    pub error_rad: f64,
    /// Integral of the error used in this step [rad s].
    pub integral_rad_s: f64,
    /// Command before saturation \[Nm\].
    pub command_unsat_nm: f64,
    /// Command sent \[Nm\].
    pub command_nm: f64,
    /// The command saturated.
    pub saturated: bool,
}

/// The controller state.
#[derive(Clone, Debug, PartialEq)]
pub struct Controller {
    gains: Gains,
    torque_limit_nm: f64,
    integral: f64,
    previous_command: f64,
}

impl Controller {
    /// A controller at rest.
    pub fn new(gains: Gains, torque_limit_nm: f64) -> Self {
        Self {
            gains,
            torque_limit_nm: torque_limit_nm.abs(),
            integral: 0.0,
            previous_command: 0.0,
        }
    }

    /// The gains.
    pub fn gains(&self) -> &Gains {
        &self.gains
    }

    /// One step: the command for this cycle, and the integral advanced by `dt`.
    pub fn step(&mut self, reference_rad: f64, m: Measurement, dt: f64) -> ControlOutput {
        let g = &self.gains;
        let e = reference_rad - m.q_m;
        let unsat =
            g.kp * e + g.ki * self.integral - g.kv * m.qdot_m - g.ku * self.previous_command;
        let command = unsat.clamp(-self.torque_limit_nm, self.torque_limit_nm);
        let saturated = command != unsat;
        let integral_used = self.integral;
        // Conditional integration: integrate unless saturated and the error would drive
        // the command further into saturation.
        let winding_up = saturated && (e * g.ki).signum() == unsat.signum();
        if !winding_up {
            self.integral += e * dt;
        }
        self.previous_command = command;
        ControlOutput {
            reference_rad,
            error_rad: e,
            integral_rad_s: integral_used,
            command_unsat_nm: unsat,
            command_nm: command,
            saturated,
        }
    }

    /// Forgets the integral and the previous command.
    pub fn reset(&mut self) {
        self.integral = 0.0;
        self.previous_command = 0.0;
    }
}

/// The reference q_Mref(t).
pub fn reference(r: &ReferenceConfig, t_s: f64) -> f64 {
    if t_s < r.start_s {
        return 0.0;
    }
    match r.kind {
        ReferenceKind::Step => r.target_rad,
        ReferenceKind::Ramp => {
            let moved = r.rate_rad_per_s * (t_s - r.start_s);
            moved.min(r.target_rad.abs()) * r.target_rad.signum()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn m(q: f64, w: f64) -> Measurement {
        Measurement { q_m: q, qdot_m: w }
    }

    #[test]
    fn hand_computed_cycles_of_the_papers_law() {
        // K = (17.36, 19.98, 10), T = 1 ms, step to 1 rad.
        let mut c = Controller::new(
            Gains {
                kp: 17.36,
                kv: 19.98,
                ki: 10.0,
                ku: 0.0,
            },
            30.0,
        );
        // k = 0: e = 1, I = 0: u = 17.36; then I = 0.001.
        let o = c.step(1.0, m(0.0, 0.0), 1e-3);
        assert_eq!((o.error_rad, o.integral_rad_s), (1.0, 0.0));
        assert!((o.command_nm - 17.36).abs() < 1e-12);
        // k = 1: q = 0.01, w = 0.5: e = 0.99, I = 0.001:
        // u = 17.36*0.99 + 10*0.001 - 19.98*0.5 = 17.1864 + 0.01 - 9.99 = 7.2064.
        let o = c.step(1.0, m(0.01, 0.5), 1e-3);
        assert!((o.integral_rad_s - 0.001).abs() < 1e-15);
        assert!((o.command_nm - 7.2064).abs() < 1e-12, "{}", o.command_nm);
        assert!(!o.saturated);
    }

    #[test]
    fn delay_state_gain_uses_the_previous_command() {
        let mut c = Controller::new(
            Gains {
                kp: 10.0,
                kv: 0.0,
                ki: 0.0,
                ku: 0.5,
            },
            100.0,
        );
        assert!((c.step(1.0, m(0.0, 0.0), 1e-3).command_nm - 10.0).abs() < 1e-12);
        // u = 10*1 - 0.5*10 = 5.
        assert!((c.step(1.0, m(0.0, 0.0), 1e-3).command_nm - 5.0).abs() < 1e-12);
    }

    #[test]
    fn saturation_and_anti_windup() {
        // Huge error: saturates at the limit and the integral does not wind up.
        let mut c = Controller::new(
            Gains {
                kp: 100.0,
                kv: 0.0,
                ki: 50.0,
                ku: 0.0,
            },
            5.0,
        );
        for _ in 0..1000 {
            let o = c.step(1.0, m(0.0, 0.0), 1e-3);
            assert_eq!(o.command_nm, 5.0);
            assert!(o.saturated && o.command_unsat_nm > 5.0);
        }
        assert_eq!(c.integral, 0.0, "no windup while saturated");
        // Saturated the other way with the error pushing further: still held.
        let o = c.step(1.0, m(1.1, 0.0), 1e-3);
        assert!((o.command_nm + 5.0).abs() < 1e-12);
        assert_eq!(c.integral, 0.0);
        // Back inside the limits: integrates again at once.
        let o = c.step(1.0, m(0.97, 0.0), 1e-3);
        assert!(!o.saturated && (o.command_nm - 3.0).abs() < 1e-9, "{o:?}");
        assert!((c.integral - 0.03e-3).abs() < 1e-15, "{}", c.integral);
        // Without saturation the integral accumulates e*dt exactly.
        let mut free = Controller::new(
            Gains {
                kp: 0.0,
                kv: 0.0,
                ki: 1.0,
                ku: 0.0,
            },
            100.0,
        );
        for _ in 0..10 {
            free.step(1.0, m(0.5, 0.0), 1e-3);
        }
        assert!((free.integral - 0.005).abs() < 1e-15);
    }

    #[test]
    fn step_and_ramp_references() {
        let step = ReferenceConfig {
            kind: ReferenceKind::Step,
            target_rad: 1.0,
            start_s: 0.5,
            rate_rad_per_s: 0.0,
        };
        assert_eq!(reference(&step, 0.4), 0.0);
        assert_eq!(reference(&step, 0.5), 1.0);
        let ramp = ReferenceConfig {
            kind: ReferenceKind::Ramp,
            target_rad: -1.0,
            start_s: 0.0,
            rate_rad_per_s: 2.0,
        };
        assert!((reference(&ramp, 0.25) + 0.5).abs() < 1e-15);
        assert_eq!(reference(&ramp, 3.0), -1.0);
    }
}
