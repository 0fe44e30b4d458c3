//! What a log is made of: its channels, the records senders hand over, the taps that take
//! them in place of a file, and the frame record both binaries log.

use super::*;

/// One topic: its name and the JSON Schema of its messages.
#[derive(Clone, Debug)]
pub struct Channel {
    /// Topic, e.g. `/plant/sync`.
    pub topic: &'static str,
    /// Schema name: stable and dotted (`hil_can.PlantSample`), never a Rust type's name.
    pub schema_name: &'static str,
    /// JSON Schema of the messages.
    pub schema: serde_json::Value,
}

impl Channel {
    /// A channel named `schema_name` whose JSON Schema is derived from `T`.
    pub fn of<T: schemars::JsonSchema>(topic: &'static str, schema_name: &'static str) -> Self {
        let schema =
            serde_json::to_value(schemars::schema_for!(T)).unwrap_or(serde_json::Value::Null);
        Self {
            topic,
            schema_name,
            schema,
        }
    }

    /// A channel with a schema given as JSON (a well-known one such as `foxglove.Log`).
    pub fn with_schema(
        topic: &'static str,
        schema_name: &'static str,
        schema: serde_json::Value,
    ) -> Self {
        Self {
            topic,
            schema_name,
            schema,
        }
    }
}

/// A record the writer thread turns into one MCAP message.
pub trait LogRecord: Send + 'static {
    /// Index into the channel list given to [`McapLog::create`].
    fn channel(&self) -> usize;
    /// Log time [ns since the Unix epoch].
    fn log_time_ns(&self) -> u64;
    /// The message's JSON.
    fn write_json(&self, out: &mut Vec<u8>) -> serde_json::Result<()>;
    /// A CAN frame record (which `logging.frames = false` leaves out).
    fn is_frame(&self) -> bool {
        false
    }
}

/// Where a log's records go in place of a file ([`McapLog::tap`]): each record and each
/// metadata record, handed over on the writer thread as it takes them, unserialised. For
/// records used where they are made and by nothing else (a sweep's runs, classified and
/// dropped), which would otherwise be serialised, written, read back and parsed.
pub trait Tap<R>: Send {
    /// One record.
    fn record(&mut self, r: &R);
    /// One metadata record.
    fn metadata(&mut self, name: &str, map: &BTreeMap<String, String>);
}

/// Which way a logged frame went, seen from the binary that logs it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Direction {
    /// Received.
    Rx,
    /// Sent.
    Tx,
}

/// A frame a binary received or sent, and when: the one frame record of both binaries'
/// logs (`/daemon/can/*`, `/emulator/can/*`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FrameRecord {
    /// Received or sent.
    pub dir: Direction,
    /// The frame.
    pub frame: can_protocol::CanFrame,
    /// When it arrived or went out \[ns since the Unix epoch\].
    pub at_ns: u64,
}

impl FrameRecord {
    /// Its channel in a log whose first two are the received and the sent frames (both
    /// binaries': `/daemon/can/rx`, `/daemon/can/tx`; `/emulator/can/rx`, `.../tx`).
    pub fn channel(&self) -> usize {
        match self.dir {
            Direction::Rx => 0,
            Direction::Tx => 1,
        }
    }

    /// The record's message: the frame as a [`FrameMessage`].
    pub fn write_json(&self, out: &mut Vec<u8>) -> serde_json::Result<()> {
        serde_json::to_writer(out, &FrameMessage::new(&self.frame))
    }
}
