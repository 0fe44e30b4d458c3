//! What the emulated drive logs: its frames, the plant's truth at each SYNC, the plant's
//! events and the drive's, on their channels.

use hil_log::{Channel, FrameMessage, FrameRecord, LogRecord, LogSender};

use crate::drive::{Record, SyncSample};
use crate::physics::Event;

pub use hil_log::Direction;

/// What the emulator logs.
#[derive(Clone, Copy, Debug)]
pub enum EmulatorRecord {
    /// A frame, with its receive or send time.
    Frame(FrameRecord),
    /// A drive record.
    Drive {
        /// The record.
        record: Record,
        /// When [ns since the Unix epoch].
        at_ns: u64,
    },
}

impl EmulatorRecord {
    /// The plant's truth at a SYNC, if this is a SYNC's record (`/plant/sync`).
    pub fn sync_truth(&self) -> Option<&crate::physics::Truth> {
        match self {
            Self::Drive {
                record: Record::Sync(s),
                ..
            } => Some(&s.truth),
            _ => None,
        }
    }
}

/// The index of `/plant/event` in [`channels`].
pub const PLANT_EVENTS: usize = 3;

/// `sender` keeping what `[logging]` asks of the emulator's log: its CAN frames (`frames`)
/// and the plant's events (`plant_events`, `/plant/event`).
pub fn keeping(
    sender: LogSender<EmulatorRecord>,
    frames: bool,
    plant_events: bool,
) -> LogSender<EmulatorRecord> {
    let s = sender.frames(frames);
    if plant_events {
        s
    } else {
        s.leave_out(PLANT_EVENTS)
    }
}

/// Topics, in [`LogRecord::channel`] order.
pub fn channels() -> Vec<Channel> {
    vec![
        Channel::of::<FrameMessage<'static>>("/emulator/can/rx", "hil_can.CanFrame"),
        Channel::of::<FrameMessage<'static>>("/emulator/can/tx", "hil_can.CanFrame"),
        Channel::of::<SyncSample>("/plant/sync", "hil_can.PlantSample"),
        Channel::of::<Event>("/plant/event", "hil_can.PlantEvent"),
        Channel::of::<Record>("/drive/event", "hil_can.DriveEvent"),
    ]
}

impl LogRecord for EmulatorRecord {
    fn channel(&self) -> usize {
        match self {
            Self::Frame(f) => f.channel(),
            Self::Drive {
                record: Record::Sync(_),
                ..
            } => 2,
            Self::Drive {
                record: Record::Plant(_),
                ..
            } => PLANT_EVENTS,
            Self::Drive { .. } => 4,
        }
    }

    fn log_time_ns(&self) -> u64 {
        match self {
            Self::Frame(f) => f.at_ns,
            Self::Drive { at_ns, .. } => *at_ns,
        }
    }

    fn write_json(&self, out: &mut Vec<u8>) -> serde_json::Result<()> {
        match self {
            Self::Frame(f) => f.write_json(out),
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

    fn is_frame(&self) -> bool {
        matches!(self, Self::Frame(_))
    }
}
