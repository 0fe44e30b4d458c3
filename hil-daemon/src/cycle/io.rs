//! The loop's side of the bus: frames out and in, each logged, the feedback up to its
//! deadline, the pacing. What the frames mean for control is `watch.rs`'s.

use std::time::{Duration, Instant};

use can_protocol::bus::Bus;
use can_protocol::cia402::State;
use can_protocol::cob;
use can_protocol::sync::SyncProducer;
use can_protocol::{CanFrame, cob::SYNC};
use hil_log::{LogClock, LogSender};

use super::follow::FollowedSync;
use super::thread::Sleeper;
use super::{Absorbed, CycleSetup, Feedback, Shared, StopCause};
use crate::config::Pace;
use crate::log::{DaemonRecord, DriveStateRecord};
use hil_log::{Direction, FrameRecord};

pub(super) struct Loop<'a> {
    pub(super) bus: &'a dyn Bus,
    pub(super) setup: &'a CycleSetup,
    pub(super) shared: &'a Shared,
    pub(super) log: Option<&'a LogSender<DaemonRecord>>,
    pub(super) clock: LogClock,
    pub(super) sync: SyncProducer,
    pub(super) tpdo1: u16,
    pub(super) tpdo2: u16,
    pub(super) rpdo1: u16,
    pub(super) rejected: u64,
    pub(super) stale: u64,
    pub(super) last_state: Option<State>,
    pub(super) last_statusword: u16,
    /// Failed bus operations (reads and writes).
    pub(super) bus_errors: std::cell::Cell<u64>,
    /// Frames refused by a full transmit queue.
    pub(super) tx_dropped: std::cell::Cell<u64>,
    /// Seen on the bus: the drive rebooted or left operational, or another master sent
    /// it an NMT command, SYNCs or setpoints.
    pub(super) lost_control: Option<StopCause>,
    /// SYNCs received while producing them: another producer's (a socket does not get
    /// its own frames back).
    pub(super) foreign_syncs: u32,
    /// Another master's SDO writes to the drive so far.
    pub(super) foreign_sdo_writes: u32,
    /// Error frames by class, and the highest error counters.
    pub(super) can_errors: std::collections::BTreeMap<&'static str, u64>,
    pub(super) error_counters_max: (u8, u8),
    /// An error frame that ends the run (bus-off; error-passive if so configured).
    pub(super) bus_stop: Option<StopCause>,
    /// A follower's SYNC met by [`Loop::drain`]: the next cycle's, with its feedback still
    /// queued behind it; taken by [`Loop::wait_sync`].
    pub(super) pending_sync: Option<Instant>,
    /// A realtime follower's watch on the period of the SYNC it follows.
    pub(super) followed: Option<FollowedSync>,
}

/// Cycles between two updates of a lockstep run's [`Shared::lead`]: a wall-clock read
/// each (a lockstep cycle makes none otherwise); what others stamp by the wall clock
/// lands within as many periods of its place on the run's timeline.
pub(super) const LEAD_EVERY: u64 = 10;

/// Cycles that lost a frame to a full transmit queue: in all, and in a row.
pub(super) struct QueueFullCount {
    pub(super) cycles: u64,
    pub(super) in_a_row: u32,
    pub(super) limit: u32,
}

impl QueueFullCount {
    /// One more such cycle; true when that makes `limit` in a row.
    pub(super) fn hit(&mut self) -> bool {
        self.cycles += 1;
        self.in_a_row += 1;
        self.in_a_row >= self.limit
    }
}

/// Why a frame did not go out.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum SendFail {
    /// The transmit queue was full: this frame is lost, the bus works.
    QueueFull,
    /// The bus failed.
    Bus,
}

impl<'a> Loop<'a> {
    /// The bus side of a cycle on `bus` for the drive of `setup`.
    pub(super) fn new(
        bus: &'a dyn Bus,
        setup: &'a CycleSetup,
        shared: &'a Shared,
        log: Option<&'a LogSender<DaemonRecord>>,
        clock: LogClock,
    ) -> Self {
        let node = setup.node;
        Loop {
            bus,
            setup,
            shared,
            log,
            clock,
            sync: SyncProducer::new(SYNC, 0),
            tpdo1: cob::tpdo(1, node),
            tpdo2: cob::tpdo(2, node),
            rpdo1: cob::rpdo(1, node),
            rejected: 0,
            stale: 0,
            bus_errors: std::cell::Cell::new(0),
            tx_dropped: std::cell::Cell::new(0),
            lost_control: None,
            foreign_syncs: 0,
            foreign_sdo_writes: 0,
            can_errors: std::collections::BTreeMap::new(),
            error_counters_max: (0, 0),
            bus_stop: None,
            last_state: None,
            last_statusword: 0,
            pending_sync: None,
            followed: (!setup.sync_producer && setup.pace == Pace::Realtime)
                .then(|| FollowedSync::new(setup.period)),
        }
    }

    /// Logs a failed bus operation: the first in full, later ones only counted.
    pub(super) fn bus_failed(&self, e: &can_protocol::bus::BusError) {
        let n = self.bus_errors.get();
        if n == 0 {
            tracing::error!("{e}");
        }
        self.bus_errors.set(n + 1);
    }

    pub(super) fn send(&self, f: &CanFrame) -> Result<(), SendFail> {
        let sent = match self.bus.send_frame(f) {
            Ok(at) => at,
            Err(e) if e.is_queue_full() => {
                let n = self.tx_dropped.get();
                if n == 0 {
                    tracing::warn!("{e} (counted from here on)");
                }
                self.tx_dropped.set(n + 1);
                return Err(SendFail::QueueFull);
            }
            Err(e) => {
                self.bus_failed(&e);
                return Err(SendFail::Bus);
            }
        };
        if let Some(l) = self.log {
            l.log(DaemonRecord::Frame(FrameRecord {
                dir: Direction::Tx,
                frame: *f,
                at_ns: self.clock.ns(sent),
            }));
        }
        Ok(())
    }

    #[inline]
    pub(super) fn rpdo(&self, controlword: u16, torque_permille: i16) -> Result<(), SendFail> {
        let [c0, c1] = controlword.to_le_bytes();
        let [t0, t1] = torque_permille.to_le_bytes();
        self.send(&CanFrame::standard(self.rpdo1, &[c0, c1, t0, t1]))
    }

    /// Discards feedback frames left over from an earlier cycle. A follower stops at a
    /// SYNC, kept for [`Loop::wait_sync`]: it began the next cycle, and what came after it
    /// is that cycle's feedback.
    #[inline]
    pub(super) fn drain(&mut self) -> Result<(), ()> {
        let past = self.bus.now();
        while let Some(r) = self
            .bus
            .read_frame_deadline(past)
            .map_err(|e| self.bus_failed(&e))?
        {
            self.note_rx(&r.frame, r.timestamp);
            self.watch_control(&r.frame, r.timestamp);
            if !self.setup.sync_producer && r.frame.standard_id() == Some(SYNC) {
                self.pending_sync = Some(r.timestamp);
                return Ok(());
            }
            let expected = match r.frame.standard_id() {
                Some(id) if id == self.tpdo1 => Some(8),
                Some(id) if id == self.tpdo2 => Some(4),
                _ => None,
            };
            if expected.is_some_and(|n| r.frame.is_remote() || r.frame.dlc() != n) {
                self.rejected += 1;
                tracing::warn!("rejected feedback frame {}: wrong length", r.frame);
            } else {
                self.stale += 1;
            }
        }
        Ok(())
    }

    /// A `/drive/state` record, stamped now on the cycle's clock.
    pub(super) fn log_drive(&self, record: DriveStateRecord) {
        if let Some(l) = self.log {
            l.log(DaemonRecord::Drive(record, self.clock.ns(self.bus.now())));
        }
    }

    pub(super) fn note_rx(&self, f: &CanFrame, at: Instant) {
        if let Some(l) = self.log {
            l.log(DaemonRecord::Frame(FrameRecord {
                dir: Direction::Rx,
                frame: *f,
                at_ns: self.clock.ns(at),
            }));
        }
    }

    /// Waits for SYNC from another producer, until `deadline`.
    pub(super) fn wait_sync(&mut self, deadline: Instant) -> Result<Option<Instant>, ()> {
        if let Some(t) = self.pending_sync.take() {
            return Ok(Some(t));
        }
        while let Some(r) = self
            .bus
            .read_frame_deadline(deadline)
            .map_err(|e| self.bus_failed(&e))?
        {
            self.note_rx(&r.frame, r.timestamp);
            self.watch_control(&r.frame, r.timestamp);
            if r.frame.standard_id() == Some(SYNC) {
                return Ok(Some(r.timestamp));
            }
        }
        Ok(None)
    }

    /// Receives TPDO1 and TPDO2 until both are in or the deadline passes.
    pub(super) fn feedback(&mut self, deadline: Instant) -> Result<Feedback, ()> {
        let mut fb = Feedback::default();
        while !fb.complete() {
            let Some(r) = self
                .bus
                .read_frame_deadline(deadline)
                .map_err(|e| self.bus_failed(&e))?
            else {
                break;
            };
            self.note_rx(&r.frame, r.timestamp);
            self.watch_control(&r.frame, r.timestamp);
            if matches!(
                self.lost_control,
                Some(StopCause::DriveRebooted | StopCause::ForeignNmt)
            ) {
                // No feedback is coming from a drive the run lost: stop waiting for it.
                break;
            }
            if fb.absorb(&r.frame, r.timestamp, self.tpdo1, self.tpdo2) == Absorbed::Rejected {
                // Looks like the drive's feedback but has the wrong length: not used.
                self.rejected += 1;
                tracing::warn!("rejected feedback frame {}: wrong length", r.frame);
            }
        }
        if fb.got_tpdo1 {
            let state = State::from_statusword(fb.statusword);
            if state != self.last_state || self.last_statusword != fb.statusword {
                if state != self.last_state {
                    self.log_drive(DriveStateRecord::State {
                        state,
                        state_code: state.map_or(-1, |s| s.code() as i8),
                        statusword: fb.statusword,
                    });
                }
                self.last_state = state;
                self.last_statusword = fb.statusword;
            }
        }
        Ok(fb)
    }

    /// Waits for `deadline`: realtime sleeps to it; in virtual time a simulated bus's
    /// clock moves on to it (lockstep), another's time is the host's (asap). Returns how
    /// far a simulated bus was past it already, still busy with earlier frames.
    #[inline]
    pub(super) fn pace(&self, sleeper: &Sleeper, deadline: Instant) -> Duration {
        if self.setup.pace == Pace::Realtime {
            sleeper.sleep_until(deadline);
            Duration::ZERO
        } else {
            self.bus.idle_until(deadline)
        }
    }

    /// A lockstep run's bus clock against the wall clock, for what others stamp by it.
    #[inline]
    pub(super) fn publish_lead(&self, shared: &Shared) {
        if self.setup.pace == Pace::Lockstep {
            shared
                .lead
                .set(self.bus.now().saturating_duration_since(Instant::now()));
        }
    }
}
