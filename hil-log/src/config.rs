//! `[logging]` of a config file, the same table for both binaries: the daemon reads all of
//! it, the standalone emulator the keys of its own log, and both refuse a key it does not
//! have.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

/// `[logging]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LoggingConfig {
    /// MCAP file; absent: `runs/<config name>-<UTC start time>.mcap`.
    pub mcap: Option<PathBuf>,
    /// Records buffered between the cycle thread and the writer.
    pub channel_capacity: usize,
    /// Per-cycle records (frames, `/control/cycle`, `/loop/timing`, the embedded
    /// emulator's truth, drive state changes). Off, the MCAP keeps only metadata, EMCYs
    /// and log lines, and the embedded emulator writes none: for soak runs, and to
    /// measure what logging costs.
    pub cycle_records: bool,
    /// CAN frames (`/daemon/can/rx`, `/daemon/can/tx`, and the embedded emulator's
    /// `/emulator/can/rx`, `/emulator/can/tx`): most of a cycle's records. Off, the rest is kept: for long
    /// runs and sweeps, where what a cycle did matters more than its frames.
    pub frames: bool,
    /// The embedded emulator's plant events (`/plant/event`: stick, breakaway, impact,
    /// separation, ...): some 1 500 a second when the plant chatters across the gap
    /// (experiment 2). Off, the rest is kept: what `sweep` logs for the runs it classifies
    /// and deletes (the classification reads the cycles and the plant's SYNC samples).
    pub plant_events: bool,
    /// Each MCAP goes on in a new numbered segment (`run.000.mcap`, `run.001.mcap`, ...)
    /// once its file reaches this size [MB, 10^6 bytes]. Absent: no size bound.
    pub max_file_mb: Option<f64>,
    /// ... or once it spans this much log time \[s\]. Absent: no time bound; with neither
    /// bound, each log is one file.
    pub max_file_s: Option<f64>,
    /// Only the newest this many segments of each log are kept (for open-ended runs).
    /// Absent: all are kept.
    pub keep_last: Option<usize>,
    /// What a failing log (a full disk, a removed device) does to the run: `stop` (the
    /// default: cause `log_failed`, through the safe stop) or `continue` (the loop goes on
    /// without logs, and the report counts what was lost).
    pub on_error: OnLogError,
    /// How the MCAPs' chunks are compressed: `zstd` (the default), `lz4` or `none` (files
    /// about twelve times the size for about 7 % less CPU; what `sweep` uses for the
    /// runs it reads once and deletes).
    pub compression: crate::Compression,
}

/// `logging.on_error`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum OnLogError {
    /// The run stops with `log_failed`.
    #[default]
    Stop,
    /// The run goes on without logs.
    Continue,
}

impl LoggingConfig {
    /// The rotation of both MCAPs, checked.
    pub fn rotation(&self) -> Result<crate::Rotation, String> {
        crate::Rotation::from_keys(self.max_file_mb, self.max_file_s, self.keep_last)
    }
}

impl Default for LoggingConfig {
    fn default() -> Self {
        Self {
            mcap: None,
            channel_capacity: 1 << 16,
            cycle_records: true,
            frames: true,
            plant_events: true,
            max_file_mb: None,
            max_file_s: None,
            keep_last: None,
            on_error: OnLogError::Stop,
            compression: crate::Compression::Zstd,
        }
    }
}
