//! The emulated drive as a [`Bus`] the daemon's cycle thread writes to directly: lockstep
//! simulation, one thread, no hand-over. A frame written is handled by the drive at once,
//! its answers are queued for the next read, and virtual time advances by each frame's
//! wire time at the bus's bit rate (the bus load is accounted, as on a real bus) and, when
//! the cycle waits for its next period ([`Bus::idle_until`]), by the bus's idle time. Every
//! frame's timestamp, the drive's heartbeats and watchdogs, and the log times of both
//! logs' records are on this clock ([`Bus::now`]): a lockstep run's MCAPs have the run's
//! simulated timeline, each frame at the instant its last bit is through.
//!
//! The drive keeps one foot on the real (in-process) bus: frames from other endpoints
//! (the daemon's tokio side: SDO, NMT) reach it, and its heartbeats, EMCYs and SDO answers
//! go out there, so supervision works as in the threaded run. The master's heartbeat is
//! fed to it in virtual time (the tokio side's wall-clock heartbeats are far too slow for
//! a clock that runs a thousand times faster), on the modeled wire like the cycle's frames
//! (`Inner::master_heartbeats`); those from the tokio side are dropped, not
//! delivered: on the modeled wire each would land at whatever cycle the wall clock had
//! reached, and delay that cycle's frames (a SYNC late, or not, by chance), so that two
//! runs of one config would differ.

use std::collections::VecDeque;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use can_protocol::CanFrame;
use can_protocol::bus::wire::WireModel;
use can_protocol::bus::{Bus, BusError, CanFilter, Received, accepts};
use can_protocol::cob::{self, Function, NodeId};
use can_protocol::heartbeat::Heartbeat;
use can_protocol::nmt::NmtState;

use crate::drive::Drive;
use crate::record::{Direction, EmulatorRecord};
use hil_log::FrameRecord;
use hil_log::{LogClock, LogSender};

/// The master's heartbeat, as the drive should see it in virtual time.
#[derive(Clone, Copy, Debug)]
pub struct MasterHeartbeat {
    /// The master's node id.
    pub node: NodeId,
    /// Its period.
    pub period: Duration,
}

/// How often (in virtual time) the real bus is looked at for frames to the drive.
pub const OUTSIDE_POLL: Duration = Duration::from_micros(500);

/// The wire time of the last frame of each of a few COB-ID classes: a cycle's frames
/// often repeat the previous cycle's exactly (the SYNC always; a stuck motor's TPDOs), and
/// the exact stuffed length (CRC and stuff bits) is a fifth of a lockstep cycle.
#[derive(Default)]
struct LengthCache {
    slots: [Option<(CanFrame, Duration)>; 8],
}

impl LengthCache {
    fn frame_time(&mut self, wire: &WireModel, f: &CanFrame) -> Duration {
        // SYNC 0x080, TPDOn 0x180.. / RPDOn 0x200.. land in slots of their own.
        let slot = &mut self.slots[(f.id().raw() >> 7) as usize & 7];
        match slot {
            Some((last, t)) if last == f => *t,
            _ => {
                let t = wire.frame_time(f);
                *slot = Some((*f, t));
                t
            }
        }
    }
}

struct Inner {
    drive: Drive,
    /// Answers for the cycle thread, filtered by its acceptance filters.
    queue: VecDeque<Received>,
    filters: Vec<CanFilter>,
    /// The drive's output of one flush, its capacity kept: no allocation per cycle.
    scratch: Vec<CanFrame>,
    /// Virtual time zero (the hand-over instant).
    base: Instant,
    /// Virtual time: `base` on by the frames' wire times and the idle time between periods.
    now: Instant,
    /// The frames' wire times alone.
    busy: Duration,
    wire: WireModel,
    lengths: LengthCache,
    master: MasterHeartbeat,
    next_master_heartbeat: Instant,
    /// When the real bus is next looked at.
    next_outside_poll: Instant,
    frames: u64,
    log: Option<LogSender<EmulatorRecord>>,
    clock: LogClock,
}

impl Inner {
    /// Charges a frame's wire time and returns the instant its last bit is through.
    fn on_wire(&mut self, f: &CanFrame) -> Instant {
        let t = self.lengths.frame_time(&self.wire, f);
        self.now += t;
        self.busy += t;
        self.frames += 1;
        self.now
    }

    fn log_frame(&self, dir: Direction, frame: CanFrame, at: Instant) {
        if let Some(l) = &self.log {
            l.log(EmulatorRecord::Frame(FrameRecord {
                dir,
                frame,
                at_ns: self.clock.ns(at),
            }));
        }
    }

    /// One frame into the drive at its virtual arrival time, then the drive's answers, then
    /// the master's heartbeats that fell due while the bus carried them.
    /// Returns when its last bit was through.
    fn deliver(&mut self, frame: &CanFrame, outside: &dyn Bus) -> Instant {
        let at = self.on_wire(frame);
        self.log_frame(Direction::Rx, *frame, at);
        self.drive.on_frame(frame, at);
        self.drive.poll(at);
        self.flush(outside, at);
        self.master_heartbeats(|due, now| due <= now);
        at
    }

    /// The master's heartbeats for which `due(its due time, now)` holds, onto the wire: each
    /// when it is due or, the bus busy then, as soon as it is free (a heartbeat that fell
    /// due during a cycle's frames goes out after the drive's answers, as from the master's
    /// transmit queue while it computes), its wire time charged like any frame's, and into
    /// the drive when its last bit is through.
    fn master_heartbeats(&mut self, due: impl Fn(Instant, Instant) -> bool) {
        // A zero period: no heartbeat (the daemon's config refuses one).
        while !self.master.period.is_zero() && due(self.next_master_heartbeat, self.now) {
            let hb = Heartbeat {
                node: self.master.node,
                state: NmtState::Operational,
            }
            .encode();
            self.now = self.now.max(self.next_master_heartbeat);
            let at = self.on_wire(&hb);
            self.log_frame(Direction::Rx, hb, at);
            self.drive.on_frame(&hb, at);
            self.next_master_heartbeat += self.master.period;
        }
    }

    /// The drive's output: to the cycle thread's queue (as its filters pass), and
    /// everything but process data to the real bus. Each frame is timestamped when its
    /// last bit is through; the drive's records at `at`, when it handled what made them.
    fn flush(&mut self, outside: &dyn Bus, at: Instant) {
        let mut out = std::mem::take(&mut self.scratch);
        out.extend(self.drive.take_output());
        if self.log.is_none() {
            // Nothing to log them to: drop the drive's records now, so they never pile up
            // between flushes that send frames.
            self.drive.records().for_each(drop);
            if out.is_empty() {
                self.scratch = out;
                return;
            }
        }
        for &f in &out {
            let sent = self.on_wire(&f);
            self.log_frame(Direction::Tx, f, sent);
            if accepts(Some(&self.filters), f.id()) {
                self.queue.push_back(Received {
                    frame: f,
                    timestamp: sent,
                });
            }
            let process_data = f
                .standard_id()
                .and_then(cob::classify)
                .is_some_and(|c| matches!(c, Function::Tpdo(..) | Function::Rpdo(..)));
            if !process_data {
                let _ = outside.write_frame(&f);
            }
        }
        out.clear();
        self.scratch = out;
        let at_ns = self.clock.ns(at);
        for record in self.drive.records() {
            if let Some(l) = &self.log {
                l.log(EmulatorRecord::Drive { record, at_ns });
            }
        }
    }
}

/// The drive, driven by the cycle thread's writes (see the module documentation).
pub struct LockstepDrive {
    inner: Mutex<Inner>,
    outside: Box<dyn Bus>,
}

impl LockstepDrive {
    /// The drive from now on in lockstep; `outside` is its endpoint on the real bus.
    pub fn new(
        mut drive: Drive,
        outside: Box<dyn Bus>,
        wire: WireModel,
        master: MasterHeartbeat,
        log: Option<LogSender<EmulatorRecord>>,
    ) -> Self {
        let base = Instant::now();
        drive.restart_heartbeat(base);
        Self {
            inner: Mutex::new(Inner {
                drive,
                queue: VecDeque::with_capacity(64),
                filters: Vec::new(),
                scratch: Vec::with_capacity(16),
                base,
                now: base,
                busy: Duration::ZERO,
                wire,
                lengths: LengthCache::default(),
                master,
                next_master_heartbeat: base,
                next_outside_poll: base,
                frames: 0,
                log,
                clock: LogClock::new(),
            }),
            outside,
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Inner> {
        // The cycle thread's (and after the run the final SDO's): never contended in a
        // cycle, never poisoned by another.
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Frames from the real bus (the tokio side's SDO, NMT, heartbeats) into the drive, at
    /// most once per [`OUTSIDE_POLL`] of virtual time: the real bus is quiet during a run
    /// (the bring-up is over before lockstep starts), and polling it at every frame was a
    /// tenth of a lockstep cycle.
    fn take_outside(&self, inner: &mut Inner) -> Result<(), BusError> {
        if inner.now < inner.next_outside_poll {
            return Ok(());
        }
        inner.next_outside_poll = inner.now + OUTSIDE_POLL;
        let master = cob::heartbeat(inner.master.node);
        while let Some(r) = self.outside.poll_frame()? {
            // The master's heartbeat comes in virtual time (`deliver`), not by the wall clock.
            if r.frame.standard_id() != Some(master) {
                inner.deliver(&r.frame, self.outside.as_ref());
            }
        }
        Ok(())
    }

    /// Frames the cycle thread's endpoint heard before the hand-over (the bring-up's
    /// traffic), first in its queue with the times they arrived, as a socket that had
    /// heard them would hold them: the cycle logs them before its first SYNC.
    pub fn heard_before(&self, frames: impl IntoIterator<Item = Received>) {
        self.lock().queue.extend(frames);
    }

    /// The bus's busy time so far (the wire time of every frame) and the frames carried.
    pub fn bus_time(&self) -> (Duration, u64) {
        let i = self.lock();
        (i.busy, i.frames)
    }
}

impl Bus for LockstepDrive {
    fn name(&self) -> &str {
        "lockstep"
    }

    fn write_frame(&self, frame: &CanFrame) -> Result<(), BusError> {
        self.send_frame(frame).map(drop)
    }

    /// When the frame's last bit was through: its answers, which the clock has moved on
    /// past, come after it.
    fn send_frame(&self, frame: &CanFrame) -> Result<Instant, BusError> {
        let mut inner = self.lock();
        self.take_outside(&mut inner)?;
        Ok(inner.deliver(frame, self.outside.as_ref()))
    }

    /// Never waits: what the drive answered is there already.
    fn read_frame_deadline(&self, _deadline: Instant) -> Result<Option<Received>, BusError> {
        let mut inner = self.lock();
        if inner.queue.is_empty() {
            self.take_outside(&mut inner)?;
        }
        Ok(inner.queue.pop_front())
    }

    fn set_filters(&self, filters: &[CanFilter]) -> Result<(), BusError> {
        self.lock().filters = filters.to_vec();
        Ok(())
    }

    fn open_sibling(&self) -> Result<Box<dyn Bus>, BusError> {
        self.outside.open_sibling()
    }

    fn take_error(&self) -> Option<socketcan::CanError> {
        self.outside.take_error()
    }

    /// Virtual time.
    fn now(&self) -> Instant {
        self.lock().now
    }

    /// The bus idles to `t`, but for the master's heartbeats that fall due before it: one
    /// due just before `t` can still be on the wire at `t`, and the SYNC is late by what
    /// is left of it, as on a real bus.
    fn idle_until(&self, t: Instant) -> Duration {
        let mut inner = self.lock();
        inner.master_heartbeats(|due, _| due < t);
        let late = inner.now.saturating_duration_since(t);
        inner.now = inner.now.max(t);
        late
    }
}

impl Drop for LockstepDrive {
    fn drop(&mut self) {
        let i = self.lock();
        tracing::info!(
            "lockstep: {} frames, {:.3} s of bus time at {} bit/s in {:.3} s of virtual time",
            i.frames,
            i.busy.as_secs_f64(),
            i.wire.bitrate,
            (i.now - i.base).as_secs_f64()
        );
    }
}

#[cfg(test)]
mod tests {
    use can_protocol::bus::InProcBus;

    use super::*;
    use crate::drive_config::DriveConfig;
    use crate::emulator_config::EmulatorConfig;
    use crate::params::PlantParams;

    /// The paper's drive in lockstep on a 1 Mbit/s wire, the master (node 0x7F) beating
    /// every `period`.
    fn lockstep(period: Duration) -> LockstepDrive {
        let drive = Drive::new(
            PlantParams::paper(),
            DriveConfig::default(),
            EmulatorConfig::default(),
            1000,
        );
        let outside = Box::new(InProcBus::new("outside").endpoint());
        let master = MasterHeartbeat {
            node: NodeId::new(0x7F).expect("node"),
            period,
        };
        LockstepDrive::new(drive, outside, WireModel::one_megabit(), master, None)
    }

    fn master_heartbeat() -> CanFrame {
        Heartbeat {
            node: NodeId::new(0x7F).expect("node"),
            state: NmtState::Operational,
        }
        .encode()
    }

    /// `periods` SYNCs, one at the start of each 1 ms period; how late each went out.
    fn syncs(bus: &LockstepDrive, periods: u32) -> Vec<Duration> {
        let start = bus.now();
        let sync = CanFrame::standard(0x080, &[]);
        (0..periods)
            .map(|k| {
                let late = bus.idle_until(start + Duration::from_millis(k.into()));
                bus.write_frame(&sync).expect("write");
                late
            })
            .collect()
    }

    /// The master's heartbeats take their wire time, as the cycle's frames do: 100 ms of
    /// SYNCs with a heartbeat every 10 ms carry 9 heartbeats more than with one an hour.
    #[test]
    fn the_masters_heartbeats_take_wire_time() {
        let (often, rarely) = (
            lockstep(Duration::from_millis(10)),
            lockstep(Duration::from_secs(3600)),
        );
        syncs(&often, 100);
        syncs(&rarely, 100);
        let ((busy_often, n_often), (busy_rarely, n_rarely)) =
            (often.bus_time(), rarely.bus_time());
        assert_eq!(n_often - n_rarely, 9);
        let hb = WireModel::one_megabit().frame_time(&master_heartbeat());
        assert_eq!(busy_often - busy_rarely, 9 * hb);
    }

    /// A heartbeat due just before a period begins is still on the wire when it does: that
    /// period's SYNC goes out late by the rest of it. Due at a period's start, the SYNC
    /// wins and the heartbeat follows it, so no SYNC is late.
    #[test]
    fn a_heartbeat_on_the_wire_at_a_periods_start_makes_its_sync_late() {
        let hb = WireModel::one_megabit().frame_time(&master_heartbeat());
        let before = Duration::from_micros(10);
        assert!(hb > before, "a heartbeat frame lasts {hb:?}");
        let late = syncs(&lockstep(Duration::from_millis(1) - before), 5);
        assert_eq!(late[0], Duration::ZERO);
        assert_eq!(late[1], hb - before, "{late:?}");
        let aligned = syncs(&lockstep(Duration::from_millis(1)), 5);
        assert!(aligned.iter().all(|l| l.is_zero()), "{aligned:?}");
    }
}
