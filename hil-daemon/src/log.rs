//! What the daemon logs to MCAP, one topic per kind.

use std::time::{Duration, Instant};

use can_protocol::CanFrame;
use can_protocol::bus::{Bus, BusError, CanFilter, ReaderWaker, Received};
use can_protocol::cia402::State;
use hil_log::{
    Channel, FoxgloveLog, FoxgloveTime, FrameMessage, FrameRecord, LogClock, LogRecord, LogSender,
};

pub use hil_log::Direction;

/// The metadata record in which `hil-daemon run` names the run, in both of its MCAPs (an
/// embedded drive's too; a standalone emulator's log has none).
pub const RUN_METADATA: &str = "run";
/// Its key: the run's identity.
pub const RUN_ID_KEY: &str = "id";
use serde::Serialize;

use crate::controller::ControlOutput;

/// One control cycle (`/control/cycle`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, schemars::JsonSchema)]
pub struct CycleRecord {
    /// Cycle number from 0.
    pub cycle: u64,
    /// Time since the first SYNC \[s\] (virtual time in `asap`: cycle x period).
    pub t_s: f64,
    /// Measured motor position \[rad\].
    pub q_m: f64,
    /// Measured motor velocity \[rad/s\].
    pub qdot_m: f64,
    /// The controller's step.
    pub control: ControlOutput,
    /// Torque command sent [per mille of rated].
    pub torque_cmd_permille: i16,
    /// Torque actual reported by the drive [per mille].
    pub torque_actual_permille: i16,
    /// Statusword received.
    pub statusword: u16,
    /// Drive state decoded from it.
    pub state: Option<State>,
    /// `state` as a number (CiA 402 order: 4 operation enabled, 7 fault, ...; -1 none).
    pub state_code: i8,
    /// Feedback arrived in time this cycle.
    pub feedback_ok: bool,
}

/// Loop timing of one cycle (`/loop/timing`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, schemars::JsonSchema)]
pub struct TimingRecord {
    /// Cycle number.
    pub cycle: u64,
    /// Wake-up latency against the deadline \[us\]; `null` in `asap` and `lockstep`
    /// pace, which wait for no deadline.
    pub wake_latency_us: Option<f64>,
    /// SYNC sent to the last feedback frame received \[us\]; `null` in a cycle that
    /// received none.
    pub sync_to_feedback_us: Option<f64>,
    /// Feedback to RPDO sent \[us\]; `null` in a cycle that received no feedback frame.
    pub compute_us: Option<f64>,
    /// Missed-feedback cycles so far.
    pub missed_feedback: u64,
    /// Overrun periods so far.
    pub overruns: u64,
    /// Lockstep: SYNCs so far that went out after their period began, the modeled bus
    /// still carrying earlier frames (0 in the other paces).
    pub late_syncs: u64,
}

/// A drive state change or EMCY (`/drive/state`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, schemars::JsonSchema)]
pub enum DriveStateRecord {
    /// The statusword's state changed.
    State {
        /// New state.
        state: Option<State>,
        /// `state` as a number (CiA 402 order; -1 none).
        state_code: i8,
        /// The statusword.
        statusword: u16,
    },
    /// An EMCY from the drive.
    Emcy {
        /// Error code.
        code: u16,
        /// Error register.
        register: u8,
        /// What the code means (CiA 301 / CiA 402), or its family.
        meaning: &'static str,
    },
    /// A CAN error frame of the cycle's socket, one record per class it reports.
    CanError {
        /// `bus_off`, `error_passive`, `error_warning`, `no_ack`, `lost_arbitration`, ...
        class: &'static str,
    },
    /// An NMT command to the drive from another master, mid-run.
    ForeignNmt {
        /// `Stop`, `EnterPreOperational`, `ResetNode` or `ResetCommunication`.
        command: &'static str,
    },
    /// A frame on the COB-ID of the run's RPDO from another master, mid-run: the drive
    /// takes its setpoints from two masters (the frame itself is on `/daemon/can/rx`).
    ForeignRpdo {
        /// The COB-ID.
        cob_id: u16,
    },
    /// An SDO write to the drive from another master, mid-run: its initiate request (the
    /// frame itself is on `/daemon/can/rx`).
    ForeignSdoWrite {
        /// Object index.
        index: u16,
        /// Sub-index.
        sub: u8,
    },
}

/// Everything the daemon logs.
#[derive(Clone, Debug)]
pub enum DaemonRecord {
    /// A frame received or sent.
    Frame(FrameRecord),
    /// A cycle.
    Cycle(CycleRecord, u64),
    /// Its timing.
    Timing(TimingRecord, u64),
    /// A drive state change or EMCY.
    Drive(DriveStateRecord, u64),
    /// A tracing event, on `foxglove.Log` (its timestamp is the log time).
    Log(FoxgloveLog, u64),
}

/// Topics, in [`LogRecord::channel`] order.
pub fn channels() -> Vec<Channel> {
    vec![
        Channel::of::<FrameMessage<'static>>("/daemon/can/rx", "hil_can.CanFrame"),
        Channel::of::<FrameMessage<'static>>("/daemon/can/tx", "hil_can.CanFrame"),
        Channel::of::<CycleRecord>("/control/cycle", "hil_can.ControlCycle"),
        Channel::of::<TimingRecord>("/loop/timing", "hil_can.LoopTiming"),
        Channel::of::<DriveStateRecord>("/drive/state", "hil_can.DriveState"),
        FoxgloveLog::channel("/log"),
    ]
}

/// A bus endpoint whose frames go into the daemon's log as the cycle's do
/// (`/daemon/can/tx` when written, `/daemon/can/rx` when read, on the cycle's `clock`):
/// for what the supervisor says to the drive once the cycle has ended (its final state,
/// by SDO), which the cycle's socket is no longer there to log.
pub struct LoggedBus {
    bus: Box<dyn Bus>,
    log: LogSender<DaemonRecord>,
    clock: LogClock,
}

impl LoggedBus {
    /// `bus`, its frames logged to `log`.
    pub fn new(bus: Box<dyn Bus>, log: LogSender<DaemonRecord>, clock: LogClock) -> Self {
        Self { bus, log, clock }
    }

    fn note(&self, dir: Direction, frame: CanFrame, at: Instant) {
        self.log.log(DaemonRecord::Frame(FrameRecord {
            dir,
            frame,
            at_ns: self.clock.ns(at),
        }));
    }
}

impl Bus for LoggedBus {
    fn name(&self) -> &str {
        self.bus.name()
    }
    fn write_frame(&self, frame: &CanFrame) -> Result<(), BusError> {
        self.send_frame(frame).map(drop)
    }
    fn send_frame(&self, frame: &CanFrame) -> Result<Instant, BusError> {
        let sent = self.bus.send_frame(frame)?;
        self.note(Direction::Tx, *frame, sent);
        Ok(sent)
    }
    fn read_frame_deadline(&self, deadline: Instant) -> Result<Option<Received>, BusError> {
        let r = self.bus.read_frame_deadline(deadline)?;
        if let Some(r) = &r {
            self.note(Direction::Rx, r.frame, r.timestamp);
        }
        Ok(r)
    }
    fn set_filters(&self, filters: &[CanFilter]) -> Result<(), BusError> {
        self.bus.set_filters(filters)
    }
    fn open_sibling(&self) -> Result<Box<dyn Bus>, BusError> {
        self.bus.open_sibling()
    }
    fn take_error(&self) -> Option<socketcan::CanError> {
        self.bus.take_error()
    }
    fn reader_waker(&self) -> Option<ReaderWaker> {
        self.bus.reader_waker()
    }
    fn now(&self) -> Instant {
        self.bus.now()
    }
    fn idle_until(&self, t: Instant) -> Duration {
        self.bus.idle_until(t)
    }
}

impl LogRecord for DaemonRecord {
    fn channel(&self) -> usize {
        match self {
            Self::Frame(f) => f.channel(),
            Self::Cycle(..) => 2,
            Self::Timing(..) => 3,
            Self::Drive(..) => 4,
            Self::Log(..) => 5,
        }
    }

    fn log_time_ns(&self) -> u64 {
        match self {
            Self::Frame(f) => f.at_ns,
            Self::Cycle(_, t) | Self::Timing(_, t) | Self::Drive(_, t) | Self::Log(_, t) => *t,
        }
    }

    fn write_json(&self, out: &mut Vec<u8>) -> serde_json::Result<()> {
        match self {
            Self::Frame(f) => f.write_json(out),
            Self::Cycle(r, _) => serde_json::to_writer(out, r),
            Self::Timing(r, _) => serde_json::to_writer(out, r),
            Self::Drive(r, _) => serde_json::to_writer(out, r),
            Self::Log(r, _) => serde_json::to_writer(out, r),
        }
    }

    fn is_frame(&self) -> bool {
        matches!(self, Self::Frame(_))
    }
}

type Sink = (hil_log::LogSender<DaemonRecord>, hil_log::LeadClock);

static SINK: std::sync::Mutex<Option<Sink>> = std::sync::Mutex::new(None);

/// Routes tracing events into this sender's MCAP, stamped by this clock (the run's, moved
/// on by a lockstep run's lead); `None`: stop, so the log can finish.
pub fn set_sink(sink: Option<(hil_log::LogSender<DaemonRecord>, hil_log::LeadClock)>) {
    *SINK.lock().unwrap_or_else(|e| e.into_inner()) = sink;
}

/// A tracing layer that writes events to `/log` of the current MCAP.
#[derive(Debug, Default)]
pub struct McapLayer;

struct Fields(String);

impl tracing::field::Visit for Fields {
    fn record_debug(&mut self, field: &tracing::field::Field, value: &dyn std::fmt::Debug) {
        use std::fmt::Write as _;
        if !self.0.is_empty() {
            self.0.push(' ');
        }
        if field.name() == "message" {
            let _ = write!(self.0, "{value:?}");
        } else {
            let _ = write!(self.0, "{}={value:?}", field.name());
        }
    }
}

impl<S: tracing::Subscriber> tracing_subscriber::Layer<S> for McapLayer {
    fn on_event(
        &self,
        event: &tracing::Event<'_>,
        _ctx: tracing_subscriber::layer::Context<'_, S>,
    ) {
        let guard = SINK.lock().unwrap_or_else(|e| e.into_inner());
        if let Some((sink, clock)) = guard.as_ref() {
            let mut f = Fields(String::new());
            event.record(&mut f);
            let meta = event.metadata();
            let at = clock.ns(std::time::Instant::now());
            let line = FoxgloveLog {
                timestamp: FoxgloveTime::from_ns(at),
                level: match *meta.level() {
                    tracing::Level::TRACE | tracing::Level::DEBUG => 1,
                    tracing::Level::INFO => 2,
                    tracing::Level::WARN => 3,
                    tracing::Level::ERROR => 4,
                },
                message: f.0,
                name: meta.target().to_owned(),
                file: meta.file().unwrap_or_default().to_owned(),
                line: meta.line().unwrap_or(0),
            };
            sink.log(DaemonRecord::Log(line, at));
        }
    }
}
