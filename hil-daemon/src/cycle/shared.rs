//! What the cycle thread and the tokio side share: a stop request and a status snapshot.

use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use can_protocol::nmt::NmtCommand;

use super::StopCause;

/// Shared between the cycle thread and the tokio side: a stop request and a status snapshot.
#[derive(Debug, Default)]
pub struct Shared {
    stop: AtomicBool,
    cause: Mutex<Option<StopCause>>,
    /// Cycles done.
    pub cycles: AtomicU64,
    /// Bits of the last reference \[rad\].
    pub reference_bits: AtomicU64,
    /// Bits of the last position \[rad\].
    pub position_bits: AtomicU64,
    /// Bits of the last torque command \[Nm\].
    pub torque_bits: AtomicU64,
    /// Last statusword.
    pub statusword: AtomicU32,
    /// Missed-feedback cycles.
    pub missed: AtomicU64,
    /// Overrun periods.
    pub overruns: AtomicU64,
    /// The cycle thread has finished its safe stop.
    pub finished: AtomicBool,
    /// How far the bus's clock runs ahead of the wall clock: set by a lockstep run, for
    /// what others stamp by the wall clock.
    pub lead: hil_log::Lead,
    /// The last foreign NMT command logged, and when it was heard.
    nmt_logged: Mutex<Option<(NmtCommand, Instant)>>,
}

/// Two hearings of one NMT command (the cycle's socket and the supervisor's) at most this
/// far apart are the same frame: their kernel stamps are equal, and sockets stamped on
/// read differ by their reads.
const SAME_NMT_WITHIN: Duration = Duration::from_millis(10);

impl Shared {
    /// Nothing done yet; a lockstep run's lead goes to `lead`.
    pub fn with_lead(lead: hil_log::Lead) -> Self {
        Self {
            lead,
            ..Self::default()
        }
    }

    /// Asks the cycle to stop; the first cause wins.
    pub fn request_stop(&self, cause: StopCause) {
        let mut c = self.cause.lock().unwrap_or_else(|e| e.into_inner());
        c.get_or_insert(cause);
        self.stop.store(true, Ordering::Release);
    }

    /// A stop was requested.
    pub fn stopping(&self) -> bool {
        self.stop.load(Ordering::Acquire)
    }

    /// The stop asked for, and its cause.
    pub fn requested(&self) -> Option<StopCause> {
        if !self.stop.load(Ordering::Acquire) {
            return None;
        }
        *self.cause.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Whether the NMT command to the drive from another master heard at `at` is still to
    /// be logged, by whichever of the cycle and the supervisor hears it first: each has
    /// its own socket, and the supervisor's stop can end the cycle before the cycle reads
    /// the frame (the vcan0 suite saw the record lost so).
    pub fn first_to_log_nmt(&self, command: NmtCommand, at: Instant) -> bool {
        let mut last = self.nmt_logged.lock().unwrap_or_else(|e| e.into_inner());
        let same = last.is_some_and(|(c, t)| {
            c == command && t.max(at).duration_since(t.min(at)) <= SAME_NMT_WITHIN
        });
        if !same {
            *last = Some((command, at));
        }
        !same
    }

    /// A value stored as f64 bits.
    pub fn f64(a: &AtomicU64) -> f64 {
        f64::from_bits(a.load(Ordering::Relaxed))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The cycle's and the supervisor's hearings of one foreign NMT command give one record;
    /// another command, or the same one later, another.
    #[test]
    fn a_foreign_nmt_command_is_logged_once_by_whoever_hears_it_first() {
        let shared = Shared::default();
        let t = Instant::now();
        let pre_op = NmtCommand::EnterPreOperational;
        assert!(shared.first_to_log_nmt(pre_op, t));
        // The other socket, the same kernel stamp, or a read a few milliseconds off.
        assert!(!shared.first_to_log_nmt(pre_op, t));
        assert!(!shared.first_to_log_nmt(pre_op, t + Duration::from_millis(4)));
        assert!(shared.first_to_log_nmt(NmtCommand::Stop, t + Duration::from_millis(5)));
        assert!(shared.first_to_log_nmt(pre_op, t + Duration::from_secs(1)));
    }
}
