//! The messages with well-known shapes: frames with ROS `can_msgs/Frame` fields, and
//! `foxglove.Log` lines.

use super::*;

/// A CAN frame as logged on the `.../can/rx` and `.../can/tx` topics (schema
/// `hil_can.CanFrame`): the fields of ROS's `can_msgs/Frame`, and the CANopen meaning of
/// the id where the predefined connection set gives one.
#[derive(Clone, Debug, PartialEq, serde::Serialize, schemars::JsonSchema)]
pub struct FrameMessage<'a> {
    /// The identifier (11 or 29 bits).
    pub id: u32,
    /// A 29-bit identifier.
    pub is_extended: bool,
    /// A remote frame.
    pub is_rtr: bool,
    /// An error frame (never, on these topics: error frames are `can_errors`).
    pub is_error: bool,
    /// Data length code.
    pub dlc: u8,
    /// The data bytes, as integers 0-255.
    pub data: &'a [u8],
    /// The CANopen function of the id (`NMT`, `SYNC`, `EMCY`, `TIME`, `TPDO1`..`TPDO4`,
    /// `RPDO1`..`RPDO4`, `SDO_TX`, `SDO_RX`, `HEARTBEAT`), or `null` outside the
    /// predefined connection set.
    pub function: Option<&'static str>,
    /// The node the id belongs to (`null` for NMT, SYNC, TIME and other ids).
    pub node: Option<u8>,
    /// The `cansend` form, e.g. `181#3706FEFFFFFF6400`.
    pub text: String,
}

impl<'a> FrameMessage<'a> {
    /// The message for a frame.
    pub fn new(frame: &'a can_protocol::CanFrame) -> Self {
        use can_protocol::cob::Function as F;
        let meaning = frame.standard_id().and_then(can_protocol::cob::classify);
        let (function, node) = match meaning {
            Some(F::Nmt) => (Some("NMT"), None),
            Some(F::Sync) => (Some("SYNC"), None),
            Some(F::Time) => (Some("TIME"), None),
            Some(F::Emcy(n)) => (Some("EMCY"), Some(n.get())),
            Some(F::Tpdo(k, n)) => (
                ["TPDO1", "TPDO2", "TPDO3", "TPDO4"]
                    .get(usize::from(k) - 1)
                    .copied(),
                Some(n.get()),
            ),
            Some(F::Rpdo(k, n)) => (
                ["RPDO1", "RPDO2", "RPDO3", "RPDO4"]
                    .get(usize::from(k) - 1)
                    .copied(),
                Some(n.get()),
            ),
            Some(F::SdoTx(n)) => (Some("SDO_TX"), Some(n.get())),
            Some(F::SdoRx(n)) => (Some("SDO_RX"), Some(n.get())),
            Some(F::Heartbeat(n)) => (Some("HEARTBEAT"), Some(n.get())),
            None => (None, None),
        };
        Self {
            id: frame.id().raw(),
            is_extended: frame.id().is_extended(),
            is_rtr: frame.is_remote(),
            is_error: false,
            dlc: frame.dlc(),
            data: frame.data(),
            function,
            node,
            text: can_protocol::text::format_frame(frame),
        }
    }
}

/// A log line on Foxglove's well-known `foxglove.Log` schema (its JSON encoding), so
/// Foxglove's Log panel shows it.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct FoxgloveLog {
    /// When [seconds and nanoseconds since the Unix epoch].
    pub timestamp: FoxgloveTime,
    /// 1 debug, 2 info, 3 warning, 4 error, 5 fatal (0 unknown).
    pub level: u8,
    /// The message and its fields.
    pub message: String,
    /// The emitter (the module's path).
    pub name: String,
    /// The source file.
    pub file: String,
    /// The line in it.
    pub line: u32,
}

/// `foxglove.Log`'s `timestamp`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub struct FoxgloveTime {
    /// Whole seconds.
    pub sec: u64,
    /// Nanoseconds within the second.
    pub nsec: u32,
}

impl FoxgloveTime {
    /// From nanoseconds since the Unix epoch.
    pub fn from_ns(ns: u64) -> Self {
        Self {
            sec: ns / 1_000_000_000,
            nsec: (ns % 1_000_000_000) as u32,
        }
    }
}

impl FoxgloveLog {
    /// The channel: topic `topic`, schema `foxglove.Log` (Foxglove's JSON Schema of it).
    pub fn channel(topic: &'static str) -> Channel {
        Channel::with_schema(
            topic,
            "foxglove.Log",
            serde_json::json!({
                "title": "foxglove.Log",
                "description": "A log message",
                "$comment": "Foxglove's well-known schema (foxglove/schemas, jsonschema)",
                "type": "object",
                "properties": {
                    "timestamp": {
                        "type": "object",
                        "title": "time",
                        "properties": {
                            "sec": {"type": "integer", "minimum": 0},
                            "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}
                        },
                        "description": "Timestamp of log message"
                    },
                    "level": {
                        "title": "foxglove.LogLevel",
                        "description": "Log level",
                        "oneOf": [
                            {"title": "UNKNOWN", "const": 0},
                            {"title": "DEBUG", "const": 1},
                            {"title": "INFO", "const": 2},
                            {"title": "WARNING", "const": 3},
                            {"title": "ERROR", "const": 4},
                            {"title": "FATAL", "const": 5}
                        ]
                    },
                    "message": {"type": "string", "description": "Log message"},
                    "name": {"type": "string", "description": "Process or node name"},
                    "file": {"type": "string", "description": "Filename"},
                    "line": {"type": "integer", "minimum": 0, "description": "Line number in the file"}
                }
            }),
        )
    }
}
