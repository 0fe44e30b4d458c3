//! The emulator's loop: frames between a [`Bus`] and the [`Drive`], records into the MCAP.
//! The same loop serves a SocketCAN interface (the binary) and the in-process bus (the
//! daemon's embedded default).

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use can_protocol::CanFrame;
use can_protocol::bus::{Bus, BusError, InProcBus};

use crate::drive::SyncSample;
use crate::drive::{Drive, DriveStats, Record};
use crate::emulator_config::EmulatorFile;
use crate::mcap_log::{Channel, FrameMessage, LogClock, LogRecord, LogSender};
use crate::physics::Event;

/// The longest the loop blocks, so a stop request is seen promptly.
const MAX_WAIT: Duration = Duration::from_millis(20);

/// Received or sent.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Direction {
    /// Received by the emulator.
    Rx,
    /// Sent by the emulator.
    Tx,
}

/// What the emulator logs.
#[derive(Clone, Copy, Debug)]
pub enum EmulatorRecord {
    /// A frame, with its receive or send time.
    Frame {
        /// Received or sent.
        dir: Direction,
        /// The frame.
        frame: CanFrame,
        /// When [ns since the Unix epoch].
        at_ns: u64,
    },
    /// A drive record.
    Drive {
        /// The record.
        record: Record,
        /// When [ns since the Unix epoch].
        at_ns: u64,
    },
}

/// Topics, in [`LogRecord::channel`] order.
pub fn channels() -> Vec<Channel> {
    vec![
        Channel::of::<FrameMessage<'static>>("/emulator/can/rx"),
        Channel::of::<FrameMessage<'static>>("/emulator/can/tx"),
        Channel::of::<SyncSample>("/plant/sync"),
        Channel::of::<Event>("/plant/event"),
        Channel::of::<Record>("/drive/event"),
    ]
}

impl LogRecord for EmulatorRecord {
    fn channel(&self) -> usize {
        match self {
            Self::Frame {
                dir: Direction::Rx, ..
            } => 0,
            Self::Frame {
                dir: Direction::Tx, ..
            } => 1,
            Self::Drive {
                record: Record::Sync(_),
                ..
            } => 2,
            Self::Drive {
                record: Record::Plant(_),
                ..
            } => 3,
            Self::Drive { .. } => 4,
        }
    }

    fn log_time_ns(&self) -> u64 {
        match self {
            Self::Frame { at_ns, .. } | Self::Drive { at_ns, .. } => *at_ns,
        }
    }

    fn write_json(&self, out: &mut Vec<u8>) -> serde_json::Result<()> {
        match self {
            Self::Frame { frame, .. } => serde_json::to_writer(out, &FrameMessage::new(frame)),
            Self::Drive {
                record: Record::Sync(s),
                ..
            } => serde_json::to_writer(out, s),
            Self::Drive {
                record: Record::Plant(e),
                ..
            } => serde_json::to_writer(out, e),
            Self::Drive { record, .. } => serde_json::to_writer(out, record),
        }
    }
}

/// Runs the drive on `bus` until `stop` is set or the bus fails.
pub fn serve(
    bus: &dyn Bus,
    drive: &mut Drive,
    log: Option<&LogSender<EmulatorRecord>>,
    clock: &LogClock,
    stop: &AtomicBool,
) -> Result<(), BusError> {
    let flush = |drive: &mut Drive| -> Result<(), BusError> {
        let now = Instant::now();
        for f in drive.take_output() {
            bus.write_frame(&f)?;
            if let Some(l) = log {
                l.log(EmulatorRecord::Frame {
                    dir: Direction::Tx,
                    frame: f,
                    at_ns: clock.ns(Instant::now()),
                });
            }
        }
        for record in drive.records() {
            if let Some(l) = log {
                l.log(EmulatorRecord::Drive {
                    record,
                    at_ns: clock.ns(now),
                });
            }
        }
        Ok(())
    };
    drive.boot(Instant::now());
    flush(drive)?;
    while !stop.load(Ordering::Relaxed) {
        let now = Instant::now();
        let deadline = drive
            .next_deadline()
            .map_or(now + MAX_WAIT, |d| d.min(now + MAX_WAIT));
        if let Some(rx) = bus.read_frame_deadline(deadline)? {
            if let Some(l) = log {
                l.log(EmulatorRecord::Frame {
                    dir: Direction::Rx,
                    frame: rx.frame,
                    at_ns: clock.ns(rx.timestamp),
                });
            }
            drive.on_frame(&rx.frame, rx.timestamp);
        }
        drive.poll(Instant::now());
        flush(drive)?;
    }
    Ok(())
}

/// The emulator on an in-process bus, in its own thread (the daemon's embedded default).
pub struct InProcEmulator {
    stop: Arc<AtomicBool>,
    handle: Option<JoinHandle<Result<DriveStats, BusError>>>,
}

impl InProcEmulator {
    /// Starts the drive of `file` on a new endpoint of `bus`.
    pub fn spawn(
        bus: &InProcBus,
        file: &EmulatorFile,
        log: Option<LogSender<EmulatorRecord>>,
    ) -> std::io::Result<Self> {
        let endpoint = bus.endpoint();
        let mut drive = Drive::new(
            file.plant,
            file.drive,
            file.emulator.clone(),
            file.period_us,
        );
        let stop = Arc::new(AtomicBool::new(false));
        let flag = Arc::clone(&stop);
        let handle = std::thread::Builder::new()
            .name("plant-emulator".into())
            .spawn(move || {
                let clock = LogClock::new();
                serve(&endpoint, &mut drive, log.as_ref(), &clock, &flag)?;
                Ok(drive.stats())
            })?;
        Ok(Self {
            stop,
            handle: Some(handle),
        })
    }

    /// Stops the drive thread and returns its counters.
    pub fn stop(mut self) -> Result<DriveStats, BusError> {
        self.stop.store(true, Ordering::Relaxed);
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
        self.stop.store(true, Ordering::Relaxed);
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}
