//! The safe stop every cause ends in: zero torque, quick stop, disable, confirmed.

use can_protocol::cia402::State;

use super::StopCause;
use super::io::Loop;
use super::thread::Sleeper;
use crate::config::Pace;

impl Loop<'_> {
    /// The safe stop: zero torque, quick stop, disable voltage, each confirmed through the
    /// TPDOs, until the drive confirms or the stop timeout. Returns (confirmed, last torque
    /// actual, a TPDO1 came at all).
    ///
    /// Zero torque is held enabled (controlword 0x000F) only for a drive last seen in
    /// operation enabled and under this run's sole command. One that left it, or that
    /// another master commands too (`foreign_setpoint`, whose effect the TPDOs may not show
    /// yet), goes straight to quick stop: a safe stop never enables a drive again.
    ///
    /// A bus that fails (interface down) is retried every period until the timeout: if it
    /// comes back in time the stop is still confirmed; otherwise the drive's own watchdogs
    /// act. On the bus's clock, as the cycle is: in lockstep its timeout is virtual time, so
    /// the stop is the same however fast the host runs it.
    pub(super) fn safe_stop(&mut self, sleeper: &Sleeper, cause: StopCause) -> (bool, i16, bool) {
        let s = self.setup;
        let start = self.bus.now();
        let end = start + s.stop_timeout;
        let quick_stop_until = start + s.stop_timeout / 2;
        let mut deadline = start;
        let mut torque = i16::MAX;
        let left_operation = matches!(self.last_state, Some(st) if st != State::OperationEnabled);
        let mut phase = u8::from(left_operation || cause == StopCause::ForeignSetpoint);
        let mut heard = false;
        while self.bus.now() < end {
            deadline += s.period;
            self.pace(sleeper, deadline);
            // Counted during the stop too (a bus-off controller restarting, say).
            self.poll_errors();
            let cw = match phase {
                0 => 0x000F,
                1 => 0x0002,
                _ => 0x0000,
            };
            let sent = self.rpdo(cw, 0).and_then(|()| {
                if s.sync_producer {
                    let sync = self.sync.next_frame();
                    self.send(&sync)
                } else {
                    Ok(())
                }
            });
            let fb = sent
                .ok()
                .and_then(|()| self.feedback(self.bus.now() + s.feedback_timeout).ok());
            let Some(fb) = fb else {
                // The next period's wait: the wall's, or lockstep's (its clock moves on to
                // the deadline at the next `pace`).
                if s.pace != Pace::Lockstep {
                    sleeper.sleep_until(deadline);
                }
                continue;
            };
            if fb.got_tpdo1 {
                torque = fb.torque_permille;
                heard = true;
            }
            let state = self.last_state;
            phase = match phase {
                0 if fb.got_tpdo1 && fb.torque_permille == 0 => 1,
                1 if !matches!(
                    state,
                    Some(State::OperationEnabled | State::QuickStopActive)
                ) || self.bus.now() > quick_stop_until =>
                {
                    2
                }
                p => p,
            };
            let disabled = matches!(
                state,
                Some(
                    State::SwitchOnDisabled
                        | State::ReadyToSwitchOn
                        | State::Fault
                        | State::NotReadyToSwitchOn
                )
            );
            if phase == 2 && fb.got_tpdo1 && disabled && torque == 0 {
                return (true, torque, true);
            }
        }
        (false, torque, heard)
    }
}
