//! One period of the cycle as a tick: pace, SYNC, feedback, the watches, the step, the
//! command, the records. [`Cycle::tick`] is the loop's body; what it commands comes from
//! its [`CommandSource`], so another source reuses all of it unchanged.

use std::ops::ControlFlow;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use can_protocol::bus::{Bus, CanFilter};
use can_protocol::cob::{self, SYNC};
use hil_log::{LogClock, LogSender};

use super::io::{LEAD_EVERY, Loop, QueueFullCount, SendFail};
use super::stats::Samples;
use super::thread::Sleeper;
use super::{
    CommandSource, CycleSetup, CycleState, CycleSummary, Feedback, HEARD_AT_MOST, Shared, Step,
    StopCause, Supervision, TimingSummary, alloc_watch,
};
use crate::config::Pace;
use crate::log::{CycleRecord, DaemonRecord, TimingRecord};

/// The cycle between set-up and stop: the bus side ([`Loop`]), the step's state, and the
/// counts and clocks of the periods so far.
pub(super) struct Cycle<'a, C> {
    lp: Loop<'a>,
    state: CycleState<C>,
    sleeper: Sleeper,
    timing: Timings,
    period_s: f64,
    /// A follower paced by the wall clock has no deadlines of its own: each SYNC that comes
    /// is its period's start (its own timer would drift against the producer's, and take
    /// each SYNC up to a period late).
    follows_sync: bool,
    slot: u64,
    cycles: u64,
    under_control: bool,
    overruns: u64,
    late_syncs: u64,
    queue_full: QueueFullCount,
    /// On the bus's clock: the wall clock, or a lockstep run's virtual time.
    deadline: Instant,
}

/// The timing series of the summary.
struct Timings {
    wake: Samples,
    s2f: Samples,
    compute: Samples,
}

/// The instants of one cycle that its timing records are made of.
struct Instants {
    /// The deadline's wake-up.
    woke: Instant,
    /// The SYNC: sent, or (a follower) received.
    t_sync: Instant,
    /// When a follower had its SYNC (from the queue, or woken by it).
    had_sync: Option<Instant>,
    /// The command sent.
    sent: Instant,
}

impl<'a, C: CommandSource> Cycle<'a, C> {
    /// The cycle on `bus`, its filters set and the bring-up's frames it heard logged.
    pub(super) fn new(
        bus: &'a dyn Bus,
        setup: &'a CycleSetup,
        source: C,
        shared: &'a Shared,
        log: Option<&'a LogSender<DaemonRecord>>,
        clock: LogClock,
    ) -> Self {
        let lp = Loop::new(bus, setup, shared, log, clock);
        listen(&lp);
        let period_s = setup.period.as_secs_f64();
        let supervision = Supervision {
            max_missed: setup.max_missed,
            max_position_rad: setup.max_position_rad,
            max_velocity_rad_per_s: setup.max_velocity_rad_per_s,
        };
        Self {
            state: CycleState::with_source(source, setup.scaling, supervision, period_s),
            sleeper: Sleeper::new(),
            timing: Timings {
                wake: Samples::new(),
                s2f: Samples::new(),
                compute: Samples::new(),
            },
            period_s,
            follows_sync: !setup.sync_producer && setup.pace == Pace::Realtime,
            slot: 0,
            cycles: 0,
            under_control: false,
            overruns: 0,
            late_syncs: 0,
            queue_full: QueueFullCount {
                cycles: 0,
                in_a_row: 0,
                limit: setup.max_tx_queue_full,
            },
            deadline: bus.now(),
            lp,
        }
    }

    /// One period; `Some` with the cause when the run is to stop.
    #[inline]
    pub(super) fn tick(&mut self) -> Option<StopCause> {
        self.period().break_value()
    }

    #[inline(always)]
    fn period(&mut self) -> ControlFlow<StopCause> {
        self.due()?;
        let woke = self.wait_deadline();
        if self.lp.drain().is_err() {
            return ControlFlow::Break(StopCause::BusError);
        }
        let Some(t_sync) = self.sync(woke)? else {
            return ControlFlow::Continue(());
        };
        let had_sync = self.follows_sync.then(|| self.lp.bus.now());
        let fb = self.feedback(t_sync)?;
        let step = self.state.step(self.slot, &fb);
        let sent = self.command(step.torque_permille)?;
        self.count_cycle(step.record.feedback_ok);
        let at = Instants {
            woke,
            t_sync,
            had_sync,
            sent,
        };
        let (wake_us, s2f_us, comp_us) = self.time(&step, &fb, &at);
        self.record(step.record, sent, wake_us, s2f_us, comp_us);
        self.publish(&step.record, &fb);
        // Supervision, after the command for this cycle went out.
        if let Some(c) = step.stop {
            return ControlFlow::Break(c);
        }
        self.next_deadline();
        ControlFlow::Continue(())
    }

    /// A stop asked for, or the run's duration reached.
    #[inline(always)]
    fn due(&self) -> ControlFlow<StopCause> {
        if let Some(c) = self.lp.shared.requested() {
            return ControlFlow::Break(c);
        }
        if self.slot as f64 * self.period_s >= self.lp.setup.duration_s {
            return ControlFlow::Break(StopCause::Duration);
        }
        ControlFlow::Continue(())
    }

    /// Waits for the period's deadline (a wall-clock follower waits for its SYNC instead);
    /// counts a SYNC the modeled bus could not put out on time. Returns when it woke.
    #[inline(always)]
    fn wait_deadline(&mut self) -> Instant {
        let late = if self.follows_sync {
            Duration::ZERO
        } else {
            self.lp.pace(&self.sleeper, self.deadline)
        };
        if !late.is_zero() {
            self.late_syncs += 1;
            if self.late_syncs == 1 {
                tracing::warn!(
                    "cycle {}: its SYNC goes out {} us after its period began: the modeled bus is still carrying earlier frames, so this period cannot carry a cycle's frames at bus.bitrate (counted as late_syncs)",
                    self.slot,
                    late.as_micros()
                );
            }
        }
        self.lp.bus.now()
    }

    /// The period's SYNC: sent, or a follower's received. `None`: no cycle this period
    /// (the next tries again).
    #[inline(always)]
    fn sync(&mut self, woke: Instant) -> ControlFlow<StopCause, Option<Instant>> {
        let setup = self.lp.setup;
        if setup.sync_producer {
            let f = self.lp.sync.next_frame();
            let t = self.lp.bus.now();
            return match self.lp.send(&f) {
                Ok(()) => ControlFlow::Continue(Some(t)),
                Err(SendFail::Bus) => ControlFlow::Break(StopCause::BusError),
                Err(SendFail::QueueFull) => {
                    // No SYNC, no cycle: the next period tries again, nothing is queued.
                    if self.queue_full.hit() {
                        return ControlFlow::Break(StopCause::TxQueueFull);
                    }
                    self.slot += 1;
                    self.deadline += setup.period;
                    ControlFlow::Continue(None)
                }
            };
        }
        match self.lp.wait_sync(woke + setup.period * 10) {
            // Taken past its feedback deadline (the host held the cycle up): a period
            // skipped, as a late producer skips one; the next SYNC is the next cycle.
            Ok(Some(t))
                if self.follows_sync
                    && self.lp.bus.now().saturating_duration_since(t) > setup.feedback_timeout =>
            {
                self.overruns += 1;
                self.slot += 1;
                ControlFlow::Continue(None)
            }
            Ok(Some(t)) => ControlFlow::Continue(Some(t)),
            Ok(None) => match self.state.no_sync() {
                Some(c) => ControlFlow::Break(c),
                None => ControlFlow::Continue(None),
            },
            Err(()) => ControlFlow::Break(StopCause::BusError),
        }
    }

    /// The drive's feedback up to its deadline after `t_sync`, and the watches: the
    /// controller's error frames and whether the run still controls the drive.
    #[inline(always)]
    fn feedback(&mut self, t_sync: Instant) -> ControlFlow<StopCause, Feedback> {
        let Ok(fb) = self.lp.feedback(t_sync + self.lp.setup.feedback_timeout) else {
            return ControlFlow::Break(StopCause::BusError);
        };
        self.lp.poll_errors();
        if let Some(c) = self.lp.bus_stop {
            return ControlFlow::Break(c);
        }
        if let Some(c) = self.lp.lost_control {
            // Before this cycle's setpoint: none goes into a drive the run lost.
            return ControlFlow::Break(c);
        }
        ControlFlow::Continue(fb)
    }

    /// The command out (controlword enable operation, the torque); when it went.
    #[inline(always)]
    fn command(&mut self, torque_permille: i16) -> ControlFlow<StopCause, Instant> {
        match self.lp.rpdo(0x000F, torque_permille) {
            Ok(()) => self.queue_full.in_a_row = 0,
            Err(SendFail::Bus) => return ControlFlow::Break(StopCause::BusError),
            // This cycle's command is lost; the next cycle sends the current one.
            Err(SendFail::QueueFull) if self.queue_full.hit() => {
                return ControlFlow::Break(StopCause::TxQueueFull);
            }
            Err(SendFail::QueueFull) => {}
        }
        ControlFlow::Continue(self.lp.bus.now())
    }

    /// One more cycle done; the first with the drive's feedback begins steady state.
    #[inline(always)]
    fn count_cycle(&mut self, feedback_ok: bool) {
        self.cycles += 1;
        if self.cycles.is_multiple_of(LEAD_EVERY) {
            self.lp.publish_lead(self.lp.shared);
        }
        if feedback_ok && !self.under_control {
            // Said once, for an operator (and the tests) to know control has begun: the
            // first cycle that closed the loop on the drive's feedback.
            self.under_control = true;
            tracing::info!(
                "first cycle done with the drive's feedback: the drive is under control"
            );
            // Steady state from here: every allocation of this thread is counted.
            alloc_watch::watch(true);
        }
    }

    /// The cycle's wake-up latency, SYNC to feedback and feedback to command \[us\], each
    /// where it was measured, pushed into the summary's series.
    #[inline(always)]
    fn time(
        &mut self,
        step: &Step,
        fb: &Feedback,
        at: &Instants,
    ) -> (Option<f64>, Option<f64>, Option<f64>) {
        // Only a realtime cycle waits for a deadline; only a cycle with a feedback frame
        // has a time from SYNC to feedback and from feedback to command.
        let us = |later: Instant, earlier: Instant| {
            later.saturating_duration_since(earlier).as_secs_f64() * 1e6
        };
        // A follower's wake-up is from its SYNC's arrival.
        let wake_us = (self.lp.setup.pace == Pace::Realtime).then(|| match at.had_sync {
            Some(had) => us(had, at.t_sync),
            None => us(at.woke, self.deadline),
        });
        let s2f_us = fb.last_at.map(|t| us(t, at.t_sync));
        let comp_us = fb.last_at.map(|t| us(at.sent, t));
        if let Some(w) = wake_us {
            self.timing.wake.push(w);
        }
        if step.record.feedback_ok
            && let (Some(s), Some(c)) = (s2f_us, comp_us)
        {
            self.timing.s2f.push(s);
            self.timing.compute.push(c);
        }
        (wake_us, s2f_us, comp_us)
    }

    /// The cycle's `/control/cycle` and `/loop/timing` records, stamped when the command
    /// went out.
    #[inline(always)]
    fn record(
        &self,
        record: CycleRecord,
        sent: Instant,
        wake_latency_us: Option<f64>,
        sync_to_feedback_us: Option<f64>,
        compute_us: Option<f64>,
    ) {
        let Some(l) = self.lp.log else {
            return;
        };
        let at = self.lp.clock.ns(sent);
        l.log(DaemonRecord::Cycle(record, at));
        l.log(DaemonRecord::Timing(
            TimingRecord {
                cycle: self.slot,
                wake_latency_us,
                sync_to_feedback_us,
                compute_us,
                missed_feedback: self.state.missed,
                overruns: self.overruns,
                late_syncs: self.late_syncs,
            },
            at,
        ));
    }

    /// The status snapshot the tokio side reads.
    #[inline(always)]
    fn publish(&self, r: &CycleRecord, fb: &Feedback) {
        let shared = self.lp.shared;
        shared.cycles.store(self.cycles, Ordering::Relaxed);
        shared
            .reference_bits
            .store(r.control.reference_rad.to_bits(), Ordering::Relaxed);
        shared
            .position_bits
            .store(r.q_m.to_bits(), Ordering::Relaxed);
        shared
            .torque_bits
            .store(r.control.command_nm.to_bits(), Ordering::Relaxed);
        shared
            .statusword
            .store(u32::from(fb.statusword), Ordering::Relaxed);
        shared.missed.store(self.state.missed, Ordering::Relaxed);
        shared.overruns.store(self.overruns, Ordering::Relaxed);
    }

    /// Next deadline; a late realtime cycle skips the missed periods (counted), never
    /// bursts.
    #[inline(always)]
    fn next_deadline(&mut self) {
        let setup = self.lp.setup;
        self.slot += 1;
        self.deadline += setup.period;
        if setup.pace == Pace::Realtime && !self.follows_sync {
            let now = Instant::now();
            if now > self.deadline {
                let behind = (now - self.deadline).as_nanos() / setup.period.as_nanos().max(1);
                let skip = behind as u64 + 1;
                self.overruns += skip;
                self.slot += skip;
                self.deadline += setup.period * skip as u32;
            }
        }
    }

    /// The safe stop for `cause` (none for a drive that left the run's state by itself),
    /// and the run's summary.
    pub(super) fn finish(
        mut self,
        cause: StopCause,
        loop_started: Instant,
        cpu_start: f64,
    ) -> CycleSummary {
        alloc_watch::watch(false);
        let loop_wall_s = loop_started.elapsed().as_secs_f64();
        let shared = self.lp.shared;
        self.lp.publish_lead(shared);
        tracing::info!("stopping: {cause:?}");
        let stopped_itself = matches!(cause, StopCause::DriveRebooted | StopCause::ForeignNmt);
        let (confirmed, heard) = if stopped_itself {
            // The drive is not in the state the run put it in: no setpoint goes into it,
            // not even the safe stop's; the caller asks its state by SDO.
            (false, false)
        } else {
            let (confirmed, _, heard) = self.lp.safe_stop(&self.sleeper, cause);
            (confirmed, heard)
        };
        self.say_stop(cause, stopped_itself, confirmed);
        // What comes after the safe stop, after it on the run's timeline.
        self.lp.publish_lead(shared);
        shared.finished.store(true, Ordering::Release);
        let lp = &mut self.lp;
        CycleSummary {
            cycles: self.cycles,
            missed_feedback: self.state.missed,
            overruns: self.overruns,
            late_syncs: self.late_syncs,
            rejected_frames: lp.rejected,
            stale_frames: lp.stale,
            final_error_rad: self.state.final_error_rad(),
            stop_cause: cause,
            stop_confirmed: confirmed,
            final_state: lp.last_state,
            final_state_from: if lp.last_state.is_some() {
                "tpdo"
            } else {
                "none"
            },
            timing_us: TimingSummary {
                wake_latency: self.timing.wake.stats(),
                sync_to_feedback: self.timing.s2f.stats(),
                compute: self.timing.compute.stats(),
            },
            loop_wall_s,
            loop_started,
            cycle_cpu_s: hil_log::process::thread_cpu_s() - cpu_start,
            can_errors: std::mem::take(&mut lp.can_errors),
            error_counters_max: lp.error_counters_max,
            tx_dropped_frames: lp.tx_dropped.get(),
            tx_queue_full_cycles: self.queue_full.cycles,
            pdos_stopped: !heard,
        }
    }

    /// What the stop left unsaid: failed bus operations, a stop not sent or not confirmed.
    fn say_stop(&self, cause: StopCause, stopped_itself: bool, confirmed: bool) {
        if self.lp.bus_errors.get() > 1 {
            tracing::error!("{} bus operations failed in all", self.lp.bus_errors.get());
        }
        if stopped_itself {
            tracing::warn!(
                "no safe stop sent: the drive left the state the run put it in ({cause:?})"
            );
        } else if !confirmed {
            tracing::error!(
                "the drive did not confirm the safe stop within {:?}",
                self.lp.setup.stop_timeout
            );
        }
    }
}

/// The cycle's filters: feedback, and what ends control at once: the drive's boot-up
/// message or heartbeat, and NMT commands or setpoints to it from another master (seen
/// here, before the next setpoint goes out, not only by the supervisor a few cycles later;
/// only here for setpoints: the supervisor's socket hears this run's own); another
/// master's SDO writes to the drive; SYNC (a follower waits for it; a producer hears only
/// others', a second producer). What queued up during the bring-up (the boot-up message,
/// pre-operational heartbeats, the SDO exchange the tokio side's socket had) is history,
/// not news of a reboot: it is logged with the time each frame arrived, not acted on.
fn listen(lp: &Loop<'_>) {
    let node = lp.setup.node;
    let filters = [
        CanFilter::standard(lp.tpdo1),
        CanFilter::standard(lp.tpdo2),
        CanFilter::standard(cob::heartbeat(node)),
        CanFilter::standard(cob::NMT),
        CanFilter::standard(lp.rpdo1),
        CanFilter::standard(cob::sdo_rx(node)),
        CanFilter::standard(SYNC),
    ];
    let _ = lp.bus.set_filters(&filters);
    for r in can_protocol::bus::queued(lp.bus).take(HEARD_AT_MOST) {
        lp.note_rx(&r.frame, r.timestamp);
    }
}
