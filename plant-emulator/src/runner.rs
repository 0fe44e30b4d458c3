//! The emulator's loop: frames between a [`Bus`] and the [`Drive`], records into the MCAP.
//! The same loop serves a SocketCAN interface (the binary) and the in-process bus (the
//! daemon's embedded default).

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use can_protocol::bus::{Bus, BusError, InProcBus, ReaderWaker, Received};

use crate::drive::{Drive, DriveStats};
use crate::emulator_config::EmulatorFile;
use crate::record::{Direction, EmulatorRecord};
use hil_log::process::thread_cpu_s;
use hil_log::{FrameRecord, LogClock, LogSender};

/// The longest the loop blocks, so a stop request is seen promptly.
const MAX_WAIT: Duration = Duration::from_millis(20);
/// Frames handled back to back before the loop looks at the stop flag and error frames.
const MAX_BATCH: usize = 256;
/// Running again later than this after the thread had leave to (the end of its wait, or
/// its previous step) is the host holding it still (a stall, a debugger, SIGSTOP), not a
/// late scheduler: [`Drive::held_still`].
/// Well above a loaded host's wake-up latency (a few ms), well below the watches a stall
/// would trip (a 100 ms heartbeat's 300 ms consumer time).
const HELD_STILL: Duration = Duration::from_millis(50);

/// A bus that fails (interface down, controller gone) stops traffic, not the drive: its
/// watchdogs go on and fault it, as a real drive's do. Only a closed bus ends the loop.
#[derive(Default)]
struct Outage {
    /// Failed reads and writes in the current outage.
    errors: u64,
}

impl Outage {
    /// The bus carried a frame: an outage, if any, is over.
    fn back(&mut self) {
        if self.errors > 0 {
            tracing::warn!("bus back after {} failed operations", self.errors);
            self.errors = 0;
        }
    }

    /// The value of `r`, or `None` after logging a failure (the first of an outage).
    fn ride<T>(&mut self, r: Result<T, BusError>) -> Result<Option<T>, BusError> {
        match r {
            Ok(v) => Ok(Some(v)),
            Err(e @ BusError::Closed { .. }) => Err(e),
            Err(e) => {
                if self.errors == 0 {
                    tracing::error!("{e}; the drive goes on without the bus");
                }
                self.errors += 1;
                Ok(None)
            }
        }
    }
}

/// Runs the drive on `bus` until `stop` is set or the bus is closed. Read and write
/// failures (e.g. `ip link set vcan0 down`) are ridden through: frames are lost, the
/// drive's timers run on.
pub fn serve(
    bus: &dyn Bus,
    drive: &mut Drive,
    log: Option<&LogSender<EmulatorRecord>>,
    clock: &LogClock,
    stop: &AtomicBool,
) -> Result<(), BusError> {
    drive.boot(Instant::now());
    let mut s = Serve {
        bus,
        drive,
        log,
        clock,
        outage: Outage::default(),
        stalls: Stalls::new(Instant::now()),
    };
    s.flush()?;
    s.stalls = Stalls::new(Instant::now());
    while !stop.load(Ordering::Relaxed) {
        s.tick()?;
    }
    Ok(())
}

/// The drive on its bus, between its boot and its stop.
struct Serve<'a> {
    bus: &'a dyn Bus,
    drive: &'a mut Drive,
    log: Option<&'a LogSender<EmulatorRecord>>,
    clock: &'a LogClock,
    outage: Outage,
    stalls: Stalls,
}

impl Serve<'_> {
    /// One round: a frame or the drive's next deadline waited for, the frames that came
    /// (a batch), the error frames, and the timers.
    ///
    /// Timers run at each frame's arrival time: after a stall the watchdogs do not see
    /// queued SYNCs as late, and a bus that is never idle still gets its heartbeats. After
    /// the frames they run at the instant the socket was last found empty, never later: a
    /// frame that arrives between that read and the timers is queued, and running them at
    /// the current time would put the watchdogs (and, on the wall clock, the plant) past
    /// it.
    fn tick(&mut self) -> Result<(), BusError> {
        let now = Instant::now();
        let deadline = self
            .drive
            .next_deadline()
            .map_or(now + MAX_WAIT, |d| d.min(now + MAX_WAIT));
        let read = self.bus.read_frame_deadline(deadline);
        let due = match &read {
            Ok(Some(rx)) => rx.timestamp.min(deadline),
            _ => deadline,
        };
        self.stalls.check(self.drive, Some(due));
        let failed = read.is_err();
        let first = self.outage.ride(read)?.flatten();
        if failed {
            // A failing socket may fail at once every time: wait out the timer slice.
            std::thread::sleep(deadline.saturating_duration_since(Instant::now()));
        }
        // Nothing came until the deadline (or the socket failed), and nothing since: the
        // timers run now, past the deadline (a watchdog due at it fires only once it has
        // passed).
        let empty_at = match first {
            Some(rx) => self.batch(rx)?,
            None => Some(Instant::now()),
        };
        while let Some(e) = self.bus.take_error() {
            self.drive.on_can_error(&e);
        }
        if let Some(at) = empty_at {
            self.drive.poll(at);
            self.flush()?;
        }
        Ok(())
    }

    /// The frames that came, from `first`, back to back up to [`MAX_BATCH`]: each at its
    /// arrival time. Returns when the socket was found empty, if it was.
    fn batch(&mut self, first: Received) -> Result<Option<Instant>, BusError> {
        let mut next = Some(first);
        let mut empty_at = None;
        let mut batch = 0;
        while let Some(rx) = next {
            self.outage.back();
            log_frame(self.log, self.clock, Direction::Rx, rx.frame, rx.timestamp);
            let at = rx.timestamp.max(self.stalls.heard_from);
            self.drive.on_frame(&rx.frame, at);
            self.drive.poll(at);
            self.flush()?;
            batch += 1;
            next = if batch < MAX_BATCH {
                let at = self.stalls.check(self.drive, None);
                let read = self
                    .outage
                    .ride(self.bus.read_frame_deadline(at))?
                    .flatten();
                if read.is_none() {
                    empty_at = Some(at);
                }
                read
            } else {
                // Frames still queued: their own times run the timers, next round.
                None
            };
        }
        Ok(empty_at)
    }

    /// The drive's output sent (each frame logged as it went) and its records logged.
    fn flush(&mut self) -> Result<(), BusError> {
        let now = Instant::now();
        for f in self.drive.take_output() {
            if self.outage.ride(self.bus.write_frame(&f))?.is_none() {
                continue;
            }
            self.outage.back();
            log_frame(self.log, self.clock, Direction::Tx, f, Instant::now());
        }
        for record in self.drive.records() {
            if let Some(l) = self.log {
                l.log(EmulatorRecord::Drive {
                    record,
                    at_ns: self.clock.ns(now),
                });
            }
        }
        Ok(())
    }
}

/// A frame received or sent, into the log (if there is one) stamped `at`.
fn log_frame(
    log: Option<&LogSender<EmulatorRecord>>,
    clock: &LogClock,
    dir: Direction,
    frame: can_protocol::CanFrame,
    at: Instant,
) {
    if let Some(l) = log {
        l.log(EmulatorRecord::Frame(FrameRecord {
            dir,
            frame,
            at_ns: clock.ns(at),
        }));
    }
}

/// Finds the times the host held the drive's thread still ([`Drive::held_still`]): the
/// thread ran again later than [`HELD_STILL`] after it had leave to (the end of a wait, or
/// its previous step).
struct Stalls {
    /// The thread's previous step.
    alive: Instant,
    /// The drive hears no frame before this, the end of the last time it was held still:
    /// what came in the meantime it hears then (a SYNC sent just before a stall of the
    /// whole process would otherwise put its watch back before the stall).
    heard_from: Instant,
}

impl Stalls {
    fn new(now: Instant) -> Self {
        Self {
            alive: now,
            heard_from: now,
        }
    }

    /// The thread runs again, now; it had leave to wait until `due` (`None`: it did not
    /// wait). Returns now.
    fn check(&mut self, drive: &mut Drive, due: Option<Instant>) -> Instant {
        let now = Instant::now();
        let expected = due.map_or(self.alive, |d| d.max(self.alive));
        if now.saturating_duration_since(expected) > HELD_STILL && drive.held_still(now) {
            self.heard_from = now;
        }
        self.alive = now;
        now
    }
}

/// The emulator on an in-process bus, in its own thread (the daemon's embedded default).
pub struct InProcEmulator {
    stop: Arc<AtomicBool>,
    /// Ends the drive thread's wait for a frame, so a stop need not wait out `MAX_WAIT`.
    waker: Option<ReaderWaker>,
    handle: Option<JoinHandle<ThreadResult>>,
}

/// What the emulator thread hands back: the drive, its log, the thread's CPU time \[s\].
type ThreadResult = Result<(Drive, Option<LogSender<EmulatorRecord>>, f64), BusError>;

impl InProcEmulator {
    /// Starts the drive of `file` on a new endpoint of `bus`.
    pub fn spawn(
        bus: &InProcBus,
        file: &EmulatorFile,
        log: Option<LogSender<EmulatorRecord>>,
    ) -> std::io::Result<Self> {
        Self::spawn_with(bus, file, log, || {})
    }

    /// [`InProcEmulator::spawn`], with `on_start` run first on the drive's thread (the
    /// embedding program's thread plan: priority, CPU).
    pub fn spawn_with(
        bus: &InProcBus,
        file: &EmulatorFile,
        log: Option<LogSender<EmulatorRecord>>,
        on_start: impl FnOnce() + Send + 'static,
    ) -> std::io::Result<Self> {
        let endpoint = bus.endpoint();
        let waker = endpoint.reader_waker();
        let mut drive = Drive::new(
            file.plant,
            file.drive,
            file.emulator.clone(),
            file.period_us,
        );
        drive.set_virtual_pace(file.virtual_pace);
        let stop = Arc::new(AtomicBool::new(false));
        let flag = Arc::clone(&stop);
        let handle = std::thread::Builder::new()
            .name("plant-emulator".into())
            .spawn(move || {
                on_start();
                let clock = LogClock::new();
                serve(&endpoint, &mut drive, log.as_ref(), &clock, &flag)?;
                Ok((drive, log, thread_cpu_s()))
            })?;
        Ok(Self {
            stop,
            waker,
            handle: Some(handle),
        })
    }

    /// Stops the drive thread and returns its counters.
    pub fn stop(self) -> Result<DriveStats, BusError> {
        self.stop_timed().map(|(stats, _)| stats)
    }

    /// Stops the drive thread; its counters and the CPU time it used \[s\].
    pub fn stop_timed(self) -> Result<(DriveStats, f64), BusError> {
        self.join().map(|(drive, _, cpu)| (drive.stats(), cpu))
    }

    /// Stops the drive thread and hands the drive over to `lockstep` on `bus` (its own
    /// endpoint there), with its log; also the CPU time the thread used \[s\].
    pub fn into_lockstep(
        self,
        bus: &InProcBus,
        master: crate::lockstep::MasterHeartbeat,
        wire: can_protocol::bus::wire::WireModel,
    ) -> Result<(crate::lockstep::LockstepDrive, f64), BusError> {
        let (drive, log, cpu) = self.join()?;
        let outside = Box::new(bus.endpoint());
        Ok((
            crate::lockstep::LockstepDrive::new(drive, outside, wire, master, log),
            cpu,
        ))
    }

    /// Asks the drive thread to stop and ends its wait for a frame.
    fn halt(&self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(w) = &self.waker {
            w.wake();
        }
    }

    fn join(mut self) -> ThreadResult {
        self.halt();
        match self.handle.take().map(JoinHandle::join) {
            Some(Ok(r)) => r,
            _ => Err(BusError::Closed {
                iface: "in-process emulator".into(),
            }),
        }
    }
}

impl Drop for InProcEmulator {
    fn drop(&mut self) {
        self.halt();
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use std::collections::VecDeque;
    use std::sync::Mutex;

    use can_protocol::CanFrame;
    use can_protocol::bus::{CanFilter, Received};
    use can_protocol::cia402::State;

    use super::*;
    use crate::drive_config::DriveConfig;
    use crate::emulator_config::{Clock, EmulatorConfig};
    use crate::params::PlantParams;

    /// The paper's drive with these emulator settings, 1 ms period.
    fn paper_drive(emu: EmulatorConfig) -> Drive {
        Drive::new(PlantParams::paper(), DriveConfig::default(), emu, 1000)
    }

    /// The paper's drive with a 20-period (20 ms) SYNC-loss window.
    fn paper_drive_20_ms_sync_window() -> Drive {
        paper_drive(EmulatorConfig {
            sync_loss_periods: 20,
            ..EmulatorConfig::default()
        })
    }

    /// A bus for the loop under test: its reads are `read` (given the deadline), its
    /// writes `write`; filters are accepted, a sibling refused.
    struct TestBus<R, W> {
        read: R,
        write: W,
    }

    impl<R, W> Bus for TestBus<R, W>
    where
        R: Fn(Instant) -> Result<Option<Received>, BusError> + Send + Sync,
        W: Fn(&CanFrame) -> Result<(), BusError> + Send + Sync,
    {
        fn name(&self) -> &str {
            "test"
        }
        fn write_frame(&self, f: &CanFrame) -> Result<(), BusError> {
            (self.write)(f)
        }
        fn read_frame_deadline(&self, deadline: Instant) -> Result<Option<Received>, BusError> {
            (self.read)(deadline)
        }
        fn set_filters(&self, _: &[CanFilter]) -> Result<(), BusError> {
            Ok(())
        }
        fn open_sibling(&self) -> Result<Box<dyn Bus>, BusError> {
            Err(BusError::Closed {
                iface: "test".into(),
            })
        }
    }

    /// A bus that sends nowhere and reads by `read`.
    fn reading<R>(read: R) -> TestBus<R, impl Fn(&CanFrame) -> Result<(), BusError>>
    where
        R: Fn(Instant) -> Result<Option<Received>, BusError> + Send + Sync,
    {
        TestBus {
            read,
            write: |_: &CanFrame| Ok(()),
        }
    }

    /// CST by SDO, NMT start, then shutdown, switch on and enable (controlwords 6, 7, 15)
    /// each with a SYNC; `at(ms, frame)` stamps them, the SYNCs at 1, 2 and 3 ms.
    fn enabling(at: impl Fn(u64, CanFrame) -> Received) -> Vec<Received> {
        let mut script = vec![
            at(
                0,
                CanFrame::standard(0x601, &[0x2F, 0x60, 0x60, 0x00, 10, 0, 0, 0]),
            ),
            at(0, CanFrame::standard(0x000, &[0x01, 0x01])),
        ];
        for (ms, cw) in [(1, 0x06), (2, 0x07), (3, 0x0F)] {
            script.push(at(ms, CanFrame::standard(0x201, &[cw, 0, 0, 0])));
            script.push(at(ms, CanFrame::standard(0x080, &[])));
        }
        script
    }

    /// The SDO write 0x1017 = 10 ms: a heartbeat every 10 ms.
    fn heartbeat_10_ms() -> CanFrame {
        CanFrame::standard(0x601, &[0x2B, 0x17, 0x10, 0x00, 10, 0, 0, 0])
    }

    /// ENETDOWN on Linux.
    const ENETDOWN: i32 = 100;

    #[test]
    fn a_bus_that_goes_down_and_up_does_not_end_the_drive() {
        // Down (reads and writes fail, as on ENETDOWN) from 20 to 80 ms, then up until
        // 150 ms; each read waits for its deadline, as a socket's does.
        let start = Instant::now();
        let down = || {
            let t = start.elapsed();
            (t > Duration::from_millis(20) && t < Duration::from_millis(80)).then(|| BusError::Io {
                iface: "flaky".into(),
                op: "write",
                source: std::io::Error::from_raw_os_error(ENETDOWN),
            })
        };
        let (first, stop) = (Mutex::new(true), AtomicBool::new(false));
        let sent = Mutex::new(Vec::new());
        let bus = TestBus {
            read: |deadline: Instant| {
                if let Some(e) = down() {
                    return Err(e);
                }
                if start.elapsed() > Duration::from_millis(150) {
                    stop.store(true, Ordering::Relaxed);
                    return Ok(None);
                }
                if std::mem::replace(&mut *first.lock().unwrap(), false) {
                    return Ok(Some(Received {
                        frame: heartbeat_10_ms(),
                        timestamp: Instant::now(),
                    }));
                }
                std::thread::sleep(deadline.saturating_duration_since(Instant::now()));
                Ok(None)
            },
            write: |f: &CanFrame| {
                if let Some(e) = down() {
                    return Err(e);
                }
                sent.lock().unwrap().push((start.elapsed(), *f));
                Ok(())
            },
        };
        let mut drive = paper_drive(EmulatorConfig::default());
        serve(&bus, &mut drive, None, &LogClock::new(), &stop).expect("rides the outage");
        let heartbeats_after = sent
            .lock()
            .unwrap()
            .iter()
            .filter(|(t, f)| f.standard_id() == Some(0x701) && *t > Duration::from_millis(80))
            .count();
        assert!(
            heartbeats_after >= 4,
            "heartbeats resume once the bus is back: {heartbeats_after} in 70 ms"
        );
    }

    #[test]
    fn a_bus_that_is_never_idle_still_gets_heartbeats() {
        // A frame always waiting (stamped as it is read) for 100 ms, after the heartbeat's
        // SDO write.
        let until = Instant::now() + Duration::from_millis(100);
        let (first, stop) = (Mutex::new(true), AtomicBool::new(false));
        let sent = Mutex::new(Vec::new());
        let bus = TestBus {
            read: |_: Instant| {
                let now = Instant::now();
                if now > until {
                    stop.store(true, Ordering::Relaxed);
                    return Ok(None);
                }
                let frame = if std::mem::replace(&mut *first.lock().unwrap(), false) {
                    heartbeat_10_ms()
                } else {
                    CanFrame::standard(0x123, &[])
                };
                Ok(Some(Received {
                    frame,
                    timestamp: now,
                }))
            },
            write: |f: &CanFrame| {
                sent.lock().unwrap().push(*f);
                Ok(())
            },
        };
        let mut drive = paper_drive(EmulatorConfig::default());
        serve(&bus, &mut drive, None, &LogClock::new(), &stop).unwrap();
        let heartbeats = sent
            .lock()
            .unwrap()
            .iter()
            .filter(|f| f.standard_id() == Some(0x701) && f.data() == [0x7F])
            .count();
        assert!(
            heartbeats >= 8,
            "one heartbeat per 10 ms while the bus is busy: {heartbeats}"
        );
    }

    #[test]
    fn queued_syncs_are_all_seen_before_the_watchdog_runs() {
        // Everything happened over 30 ms while the emulator was not scheduled; SYNCs came
        // every few ms, well inside a 20-period (20 ms) SYNC-loss window. The script is
        // handed out at once, as a socket does after the reader stalled.
        let base = Instant::now() - Duration::from_millis(30);
        let at = |ms: u64, frame: CanFrame| Received {
            frame,
            timestamp: base + Duration::from_millis(ms),
        };
        let mut script = enabling(at);
        for ms in [12, 21, 29] {
            script.push(at(ms, CanFrame::standard(0x080, &[])));
        }
        let (frames, stop) = (Mutex::new(VecDeque::from(script)), AtomicBool::new(false));
        let bus = reading(|_| {
            let next = frames.lock().unwrap().pop_front();
            if next.is_none() {
                stop.store(true, Ordering::Relaxed);
            }
            Ok(next)
        });
        let mut drive = paper_drive_20_ms_sync_window();
        serve(&bus, &mut drive, None, &LogClock::new(), &stop).unwrap();
        assert_eq!(drive.stats().syncs, 6);
        assert_eq!(
            drive.state(),
            State::OperationEnabled,
            "no false SYNC-loss fault"
        );
    }

    #[test]
    fn a_master_gone_silent_faults_the_drive_once_the_sync_window_has_passed() {
        // The drive enabled, then nothing for 200 ms: each read waits for its deadline, as
        // a socket's does. A 20 ms SYNC-loss window is due 20 ms after the last SYNC.
        let now = Instant::now();
        let until = now + Duration::from_millis(200);
        let script = enabling(|_, frame| Received {
            frame,
            timestamp: now,
        });
        let (frames, stop) = (Mutex::new(VecDeque::from(script)), AtomicBool::new(false));
        let bus = reading(|deadline: Instant| {
            if let Some(rx) = frames.lock().unwrap().pop_front() {
                return Ok(Some(rx));
            }
            if Instant::now() >= until {
                stop.store(true, Ordering::Relaxed);
                return Ok(None);
            }
            std::thread::sleep(
                deadline
                    .min(until)
                    .saturating_duration_since(Instant::now()),
            );
            Ok(None)
        });
        let mut drive = paper_drive_20_ms_sync_window();
        serve(&bus, &mut drive, None, &LogClock::new(), &stop).unwrap();
        assert_eq!(drive.stats().syncs, 3);
        assert_eq!(drive.state(), State::Fault, "the SYNC-loss watchdog fired");
    }

    #[test]
    fn on_the_wall_clock_frames_that_arrive_after_an_empty_read_are_sampled_at_their_arrival() {
        // NMT start and a SYNC; when the socket is first found empty two SYNCs arrive just
        // after that read (1 and 2 us later, read on the next call) while the reader is
        // still busy: the read returns only once both are in the past.
        let start = Instant::now();
        let script = [
            CanFrame::standard(0x000, &[0x01, 0x01]),
            CanFrame::standard(0x080, &[]),
        ]
        .map(|frame| Received {
            frame,
            timestamp: start,
        });
        let (frames, stop) = (Mutex::new(VecDeque::from(script)), AtomicBool::new(false));
        let empty_reads = Mutex::new(0);
        let bus = reading(|_| {
            let mut q = frames.lock().unwrap();
            if let Some(rx) = q.pop_front() {
                return Ok(Some(rx));
            }
            let mut empty = empty_reads.lock().unwrap();
            *empty += 1;
            if *empty == 1 {
                let t = Instant::now();
                for us in [1, 2] {
                    q.push_back(Received {
                        frame: CanFrame::standard(0x080, &[]),
                        timestamp: t + Duration::from_micros(us),
                    });
                }
                while Instant::now() <= t + Duration::from_micros(2) {
                    std::hint::spin_loop();
                }
            } else {
                stop.store(true, Ordering::Relaxed);
            }
            Ok(None)
        });
        let mut drive = paper_drive(EmulatorConfig {
            clock: Clock::Wall,
            ..EmulatorConfig::default()
        });
        let path = std::env::temp_dir().join(format!("late-arrivals-{}.mcap", std::process::id()));
        let log =
            hil_log::McapLog::<EmulatorRecord>::create(&path, crate::record::channels(), 1024)
                .unwrap();
        let sender = log.sender().lossless();
        serve(&bus, &mut drive, Some(&sender), &LogClock::new(), &stop).unwrap();
        drop(sender);
        log.finish().unwrap();
        let back = hil_log::read_log(&path).unwrap();
        std::fs::remove_file(&path).unwrap();
        let t: Vec<f64> = back
            .messages
            .iter()
            .filter(|(topic, _, _)| topic == "/plant/sync")
            .map(|(_, _, json)| {
                let v: serde_json::Value = serde_json::from_str(json).unwrap();
                v["truth"]["t_s"].as_f64().unwrap()
            })
            .collect();
        assert_eq!(t.len(), 3, "three SYNCs: {t:?}");
        // The plant is at each SYNC's arrival: 1 and 2 us after the empty read, 1 us
        // apart; not both at the instant the loop next looked at the clock.
        assert!(t[1] > t[0] && t[2] > t[1], "plant time grows: {t:?}");
        assert!(
            ((t[2] - t[1]) - 1e-6).abs() < 1e-9,
            "the SYNCs 1 us apart are sampled 1 us apart: {t:?}"
        );
    }
}
