//! One cycle as a plain step: what the cycle decides from the feedback frames it was given,
//! with no bus, no clock and no log. The loops around it (the realtime and asap thread in
//! `cycle::tick`, lockstep through the same thread with the drive as its bus) only move
//! frames and time.

use std::time::Instant;

use can_protocol::CanFrame;
use can_protocol::cia402::State;

use super::{Scaling, StopCause};
use crate::config::ReferenceConfig;
use crate::controller::{ControlOutput, Controller, Measurement, reference};
use crate::log::CycleRecord;

/// Feedback of one cycle, as decoded from TPDO1 and TPDO2.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Feedback {
    /// Statusword (TPDO1).
    pub statusword: u16,
    /// Position actual \[counts\] (TPDO1).
    pub position_raw: i32,
    /// Torque actual [per mille] (TPDO1).
    pub torque_permille: i16,
    /// Velocity actual [velocity units] (TPDO2).
    pub velocity_raw: i32,
    /// TPDO1 arrived.
    pub got_tpdo1: bool,
    /// TPDO2 arrived.
    pub got_tpdo2: bool,
    /// When the last of them arrived.
    pub last_at: Option<Instant>,
}

/// What [`Feedback::absorb`] made of a frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Absorbed {
    /// TPDO1 or TPDO2, used.
    Used,
    /// On a feedback id with the wrong length or as a remote frame: rejected.
    Rejected,
    /// Not feedback.
    Other,
}

impl Feedback {
    /// Both feedback PDOs are in.
    pub fn complete(&self) -> bool {
        self.got_tpdo1 && self.got_tpdo2
    }

    /// Takes a received frame into the feedback if it is TPDO1 (`tpdo1`) or TPDO2.
    pub fn absorb(&mut self, frame: &CanFrame, at: Instant, tpdo1: u16, tpdo2: u16) -> Absorbed {
        let d = frame.data();
        match frame.standard_id() {
            Some(id) if id == tpdo1 && !frame.is_remote() && d.len() == 8 => {
                self.statusword = u16::from_le_bytes([d[0], d[1]]);
                self.position_raw = i32::from_le_bytes([d[2], d[3], d[4], d[5]]);
                self.torque_permille = i16::from_le_bytes([d[6], d[7]]);
                self.got_tpdo1 = true;
                self.last_at = Some(at);
                Absorbed::Used
            }
            Some(id) if id == tpdo2 && !frame.is_remote() && d.len() == 4 => {
                self.velocity_raw = i32::from_le_bytes([d[0], d[1], d[2], d[3]]);
                self.got_tpdo2 = true;
                self.last_at = Some(at);
                Absorbed::Used
            }
            Some(id) if id == tpdo1 || id == tpdo2 => Absorbed::Rejected,
            _ => Absorbed::Other,
        }
    }
}

/// The limits the cycle supervises.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Supervision {
    /// Consecutive missed feedback that stops the run.
    pub max_missed: u32,
    /// |q_M| limit \[rad\].
    pub max_position_rad: f64,
    /// |qdot_M| limit \[rad/s\].
    pub max_velocity_rad_per_s: f64,
}

/// What one cycle decided.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Step {
    /// The torque command to send in RPDO1 [per mille of rated].
    pub torque_permille: i16,
    /// The `/control/cycle` record of this cycle.
    pub record: CycleRecord,
    /// The run must stop (after this cycle's command went out).
    pub stop: Option<StopCause>,
}

/// What the cycle commands: a torque for each cycle with complete feedback, from the
/// measured motor state. The LQ controller tracking its reference ([`Tracking`]) is one;
/// another source (an identification experiment) reuses the bring-up, the watches, the
/// records and the safe stop unchanged. On missed feedback the cycle holds the last
/// command and does not ask.
pub trait CommandSource {
    /// The command for the cycle at `t_s` \[s\] (slot times period), from `measurement`;
    /// `period_s` is the cycle's period.
    fn command(&mut self, t_s: f64, measurement: Measurement, period_s: f64) -> ControlOutput;
}

/// The LQ controller tracking the configured reference: the run's command source.
pub struct Tracking {
    controller: Controller,
    reference: ReferenceConfig,
}

impl Tracking {
    /// `controller` tracking `reference`.
    pub fn new(controller: Controller, reference: ReferenceConfig) -> Self {
        Self {
            controller,
            reference,
        }
    }
}

impl CommandSource for Tracking {
    fn command(&mut self, t_s: f64, measurement: Measurement, period_s: f64) -> ControlOutput {
        self.controller
            .step(reference(&self.reference, t_s), measurement, period_s)
    }
}

/// The cycle's state from one cycle to the next, commanding what its source `C` gives.
pub struct CycleState<C = Tracking> {
    source: C,
    scaling: Scaling,
    supervision: Supervision,
    period_s: f64,
    /// Last raw position and its unwrapped sum.
    position: Option<(i32, i64)>,
    last_feedback_slot: u64,
    last_meas: Measurement,
    last_out: Option<ControlOutput>,
    /// Cycles without complete feedback, in all and in a row.
    pub missed: u64,
    consecutive: u32,
}

impl CycleState<Tracking> {
    /// The state before the first cycle of `controller` tracking `reference`.
    pub fn new(
        controller: Controller,
        scaling: Scaling,
        reference: ReferenceConfig,
        supervision: Supervision,
        period_s: f64,
    ) -> Self {
        let source = Tracking::new(controller, reference);
        Self::with_source(source, scaling, supervision, period_s)
    }
}

impl<C: CommandSource> CycleState<C> {
    /// The state before the first cycle, commanding what `source` gives.
    pub fn with_source(
        source: C,
        scaling: Scaling,
        supervision: Supervision,
        period_s: f64,
    ) -> Self {
        Self {
            source,
            scaling,
            supervision,
            period_s,
            position: None,
            last_feedback_slot: 0,
            last_meas: Measurement {
                q_m: 0.0,
                qdot_m: 0.0,
            },
            last_out: None,
            missed: 0,
            consecutive: 0,
        }
    }

    /// A cycle that got no SYNC to answer (another producer's SYNC did not come): counted
    /// as missed feedback; the stop cause if that makes too many in a row.
    pub fn no_sync(&mut self) -> Option<StopCause> {
        self.missed += 1;
        self.consecutive += 1;
        (self.consecutive >= self.supervision.max_missed).then_some(StopCause::NoFeedback)
    }

    /// The reference minus the position at the last step \[rad\].
    pub fn final_error_rad(&self) -> f64 {
        self.last_out.map_or(0.0, |o| o.error_rad)
    }

    /// The motor's position and velocity from complete feedback at `slot`: the 32-bit
    /// position unwrapped across rollover, the velocity the drive's or (a coarse unit) the
    /// position difference over the periods since the last feedback.
    fn measure(&mut self, slot: u64, fb: &Feedback) {
        let s = self.scaling;
        self.consecutive = 0;
        let acc = match self.position {
            Some((prev, acc)) => acc + i64::from(fb.position_raw.wrapping_sub(prev)),
            None => i64::from(fb.position_raw),
        };
        let prev_acc = self.position.map(|(_, a)| a);
        self.position = Some((fb.position_raw, acc));
        let qdot_m = if s.velocity_from_position {
            // Over the periods since the last feedback (a missed one spans two).
            let periods = slot.saturating_sub(self.last_feedback_slot).max(1) as f64;
            prev_acc.map_or(0.0, |p| {
                (acc - p) as f64 * s.rad_per_count / (self.period_s * periods)
            })
        } else {
            f64::from(fb.velocity_raw) / s.velocity_units_per_rad_s
        };
        self.last_feedback_slot = slot;
        self.last_meas = Measurement {
            q_m: acc as f64 * s.rad_per_count,
            qdot_m,
        };
    }

    /// One cycle at `slot` (time `slot` x period): the measurement from the feedback, the
    /// controller (or, on missed feedback, the previous command held), the torque command
    /// and the supervision.
    pub fn step(&mut self, slot: u64, fb: &Feedback) -> Step {
        let s = self.scaling;
        let t_s = slot as f64 * self.period_s;
        let ok = fb.complete();
        if ok {
            self.measure(slot, fb);
        } else {
            self.missed += 1;
            self.consecutive += 1;
        }
        let state = State::from_statusword(fb.statusword);
        // On missed feedback the previous command is held; the controller does not step.
        let out = if ok {
            self.source.command(t_s, self.last_meas, self.period_s)
        } else {
            self.last_out.unwrap_or(ControlOutput {
                reference_rad: 0.0,
                error_rad: 0.0,
                integral_rad_s: 0.0,
                command_unsat_nm: 0.0,
                command_nm: 0.0,
                saturated: false,
            })
        };
        self.last_out = Some(out);
        let max_permille = f64::from(s.max_torque_permille);
        let torque_permille = (out.command_nm / s.rated_torque_nm * 1000.0)
            .round()
            .clamp(-max_permille, max_permille) as i16;
        let m = self.last_meas;
        let v = self.supervision;
        let stop = if self.consecutive >= v.max_missed {
            Some(StopCause::NoFeedback)
        } else if fb.got_tpdo1 && state != Some(State::OperationEnabled) {
            Some(StopCause::DriveFault)
        } else if ok && m.q_m.abs() > v.max_position_rad {
            Some(StopCause::PositionLimit)
        } else if ok && m.qdot_m.abs() > v.max_velocity_rad_per_s {
            Some(StopCause::VelocityLimit)
        } else {
            None
        };
        Step {
            torque_permille,
            record: CycleRecord {
                cycle: slot,
                t_s,
                q_m: m.q_m,
                qdot_m: m.qdot_m,
                control: out,
                torque_cmd_permille: torque_permille,
                torque_actual_permille: fb.torque_permille,
                statusword: fb.statusword,
                state,
                state_code: state.map_or(-1, |s| s.code() as i8),
                feedback_ok: ok,
            },
            stop,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::ReferenceKind;
    use crate::design::Gains;

    const TPDO1: u16 = 0x181;
    const TPDO2: u16 = 0x281;

    fn state(max_missed: u32) -> CycleState {
        CycleState::new(
            Controller::new(
                Gains {
                    kp: 10.0,
                    kv: 1.0,
                    ki: 0.0,
                    ku: 0.0,
                },
                30.0,
            ),
            Scaling {
                rad_per_count: 1e-3,
                velocity_units_per_rad_s: 1000.0,
                velocity_from_position: false,
                rated_torque_nm: 10.0,
                max_torque_permille: 3000,
            },
            ReferenceConfig {
                kind: ReferenceKind::Step,
                target_rad: 1.0,
                start_s: 0.0,
                rate_rad_per_s: 1.0,
            },
            Supervision {
                max_missed,
                max_position_rad: 10.0,
                max_velocity_rad_per_s: 100.0,
            },
            1e-3,
        )
    }

    /// TPDO1 (statusword 0x0237 = operation enabled, position) and TPDO2 (velocity).
    fn feedback(position: i32, velocity: i32) -> Feedback {
        let now = Instant::now();
        let mut fb = Feedback::default();
        let p = position.to_le_bytes();
        let t1 = CanFrame::standard(TPDO1, &[0x37, 0x02, p[0], p[1], p[2], p[3], 0, 0]);
        let t2 = CanFrame::standard(TPDO2, &velocity.to_le_bytes());
        assert_eq!(fb.absorb(&t1, now, TPDO1, TPDO2), Absorbed::Used);
        assert_eq!(fb.absorb(&t2, now, TPDO1, TPDO2), Absorbed::Used);
        fb
    }

    #[test]
    fn a_step_is_a_function_of_the_state_and_the_frames() {
        let (mut a, mut b) = (state(5), state(5));
        for k in 0..50 {
            let fb = feedback(k * 3, 100);
            assert_eq!(a.step(k as u64, &fb), b.step(k as u64, &fb));
        }
        // Position 0, error 1 rad, velocity 0.1 rad/s: tau = 10 x 1 - 1 x 0.1 = 9.9 Nm.
        let s = state(5).step(0, &feedback(0, 100)).torque_permille;
        assert_eq!(s, 990);
    }

    #[test]
    fn wrong_length_and_foreign_frames_are_not_feedback() {
        let now = Instant::now();
        let mut fb = Feedback::default();
        let short = CanFrame::standard(TPDO1, &[0; 7]);
        assert_eq!(fb.absorb(&short, now, TPDO1, TPDO2), Absorbed::Rejected);
        assert_eq!(
            fb.absorb(&CanFrame::standard(0x701, &[5]), now, TPDO1, TPDO2),
            Absorbed::Other
        );
        assert!(!fb.complete());
    }

    #[test]
    fn missed_feedback_holds_the_command_and_stops_at_the_limit() {
        let mut s = state(3);
        let first = s.step(0, &feedback(0, 0));
        let none = Feedback::default();
        let held = s.step(1, &none);
        assert_eq!(held.torque_permille, first.torque_permille);
        assert!(!held.record.feedback_ok);
        assert_eq!(s.step(2, &none).stop, None);
        assert_eq!(s.step(3, &none).stop, Some(StopCause::NoFeedback));
        assert_eq!(s.missed, 3);
    }

    #[test]
    fn position_rollover_is_unwrapped_and_limits_stop() {
        let mut s = state(5);
        s.step(0, &feedback(i32::MAX - 1, 0));
        let r = s.step(1, &feedback(i32::MIN + 1, 0)).record;
        // Three counts on, across the 32-bit rollover.
        assert!(
            (r.q_m - f64::from(i32::MAX - 1) * 1e-3 - 3e-3).abs() < 1e-9,
            "{r:?}"
        );
        assert_eq!(r.cycle, 1);
        let far = state(5).step(0, &feedback(20_000, 0));
        assert_eq!(far.stop, Some(StopCause::PositionLimit));
    }
}
