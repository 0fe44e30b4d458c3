#![deny(missing_docs)]
//! What a run records, shared by both binaries: MCAP logs and the CPU time a thread used.
//!
//! MCAP logging runs on a writer thread fed by a bounded channel.
//!
//! Senders hand over small `Copy` records ([`LogRecord`]); JSON is produced on the writer
//! thread, so logging costs the sender one non-blocking channel send and no allocation.
//! When the channel is full the record is dropped and counted, never waited for. Every
//! topic has a JSON Schema (`jsonschema` encoding) so Foxglove and PlotJuggler can plot
//! every field. The writer finishes a chunk at least once a second, so a crash leaves a
//! file readable up to the last chunk; [`McapLog::finish`] writes the summary. zstd (level
//! 1) runs single-threaded, off the real-time path.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{self, SyncSender, TryRecvError, TrySendError};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

pub mod config;
pub mod process;

mod clock;
mod health;
mod messages;
mod read;
mod record;
mod recover;
mod rotation;
mod writer;

pub use clock::*;
pub use health::*;
pub use messages::*;
pub use read::*;
pub use record::*;
pub use recover::*;
pub use rotation::*;
pub use writer::*;

pub use config::{LoggingConfig, OnLogError};

#[cfg(test)]
mod tests;
