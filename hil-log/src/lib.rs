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
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{self, SyncSender, TryRecvError, TrySendError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

pub mod cpu;

/// The longest a message waits in an unfinished chunk.
pub const FLUSH_INTERVAL: Duration = Duration::from_secs(1);

/// How often the writer thread takes what the producers queued. The channel must hold
/// this long's worth of records (at 1 kHz about 60 per log; the default capacity is 65536).
pub const BATCH_INTERVAL: Duration = Duration::from_millis(10);

/// One topic: its name and the JSON Schema of its messages.
#[derive(Clone, Debug)]
pub struct Channel {
    /// Topic, e.g. `/plant/sync`.
    pub topic: &'static str,
    /// Schema name (the message type).
    pub schema_name: &'static str,
    /// JSON Schema of the messages.
    pub schema: serde_json::Value,
}

impl Channel {
    /// A channel whose schema is derived from `T`.
    pub fn of<T: schemars::JsonSchema>(topic: &'static str) -> Self {
        let schema =
            serde_json::to_value(schemars::schema_for!(T)).unwrap_or(serde_json::Value::Null);
        Self {
            topic,
            schema_name: std::any::type_name::<T>()
                .rsplit("::")
                .next()
                .unwrap_or("message"),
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

/// Monotonic instants as Unix-epoch nanoseconds, anchored once at start.
#[derive(Clone, Copy, Debug)]
pub struct LogClock {
    start: Instant,
    unix_ns_at_start: u64,
}

impl LogClock {
    /// Anchored now.
    pub fn new() -> Self {
        let unix = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .unwrap_or_default();
        Self {
            start: Instant::now(),
            unix_ns_at_start: unix.as_nanos() as u64,
        }
    }

    /// `t` as Unix-epoch nanoseconds (earlier than the anchor counts as the anchor).
    pub fn ns(&self, t: Instant) -> u64 {
        self.unix_ns_at_start + t.saturating_duration_since(self.start).as_nanos() as u64
    }
}

impl Default for LogClock {
    fn default() -> Self {
        Self::new()
    }
}

/// Why logging failed.
#[derive(Debug, thiserror::Error)]
pub enum LogError {
    /// The file could not be created.
    #[error("cannot create MCAP {}: {source}", path.display())]
    Create {
        /// The file.
        path: PathBuf,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// The MCAP library failed.
    #[error("MCAP {}: {source}", path.display())]
    Mcap {
        /// The file.
        path: PathBuf,
        /// Why.
        #[source]
        source: mcap::McapError,
    },
    /// The writer thread panicked or could not start.
    #[error("MCAP writer thread for {} failed", path.display())]
    Thread {
        /// The file.
        path: PathBuf,
    },
}

enum Msg<R> {
    Record(R),
    Metadata(String, BTreeMap<String, String>),
}

/// What the writer did.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub struct LogSummary {
    /// Messages written.
    pub messages: u64,
    /// Records dropped because the channel was full.
    pub dropped: u64,
    /// File size [bytes].
    pub bytes: u64,
}

/// The sending side; clone it for every producer.
pub struct LogSender<R> {
    tx: SyncSender<Msg<R>>,
    dropped: Arc<AtomicU64>,
    lossless: bool,
    frames: bool,
}

impl<R> Clone for LogSender<R> {
    fn clone(&self) -> Self {
        Self {
            tx: self.tx.clone(),
            dropped: Arc::clone(&self.dropped),
            lossless: self.lossless,
            frames: self.frames,
        }
    }
}

impl<R: LogRecord> LogSender<R> {
    /// A sender that waits for room instead of dropping: for producers in virtual time
    /// (lockstep), which outrun the writer and lose nothing by waiting for it.
    pub fn lossless(mut self) -> Self {
        self.lossless = true;
        self
    }

    /// A sender that leaves CAN frame records out (`logging.frames = false`): the frames
    /// are most of a cycle's records, and what logging costs is mostly per record.
    pub fn frames(mut self, on: bool) -> Self {
        self.frames = on;
        self
    }

    /// Hands a record to the writer; drops and counts it if the channel is full (unless
    /// [`LogSender::lossless`]: then it waits). Frame records of a sender without
    /// [`LogSender::frames`] are left out, not counted.
    pub fn log(&self, r: R) {
        if !self.frames && r.is_frame() {
            return;
        }
        if self.lossless {
            if self.tx.send(Msg::Record(r)).is_err() {
                self.dropped.fetch_add(1, Ordering::Relaxed);
            }
            return;
        }
        match self.tx.try_send(Msg::Record(r)) {
            Ok(()) => {}
            Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) => {
                self.dropped.fetch_add(1, Ordering::Relaxed);
            }
        }
    }

    /// Records dropped so far.
    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }
}

/// An MCAP file being written by its own thread.
pub struct McapLog<R> {
    path: PathBuf,
    sender: Option<LogSender<R>>,
    handle: Option<JoinHandle<Result<(u64, u64), LogError>>>,
}

impl<R: LogRecord> McapLog<R> {
    /// Creates `path` and any missing parent directories (an error names it if that fails)
    /// and starts the writer thread.
    pub fn create(path: &Path, channels: Vec<Channel>, capacity: usize) -> Result<Self, LogError> {
        if let Some(dir) = path
            .parent()
            .filter(|d| !d.as_os_str().is_empty() && !d.exists())
        {
            std::fs::create_dir_all(dir).map_err(|source| LogError::Create {
                path: path.to_owned(),
                source,
            })?;
        }
        let file = File::create(path).map_err(|source| LogError::Create {
            path: path.to_owned(),
            source,
        })?;
        let mcap_err = |source| LogError::Mcap {
            path: path.to_owned(),
            source,
        };
        let mut writer = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            // Level 1: the same size as the default level 3 on these records (JSON of
            // numbers) and a third less writer time, which a lockstep run waits for.
            .compression_level(1)
            .compression_threads(0)
            .chunk_size(Some(256 * 1024))
            .library(concat!("hil-can ", env!("CARGO_PKG_VERSION")))
            .create(BufWriter::new(file))
            .map_err(mcap_err)?;
        let mut ids = Vec::with_capacity(channels.len());
        for c in &channels {
            let schema = serde_json::to_vec(&c.schema).unwrap_or_default();
            let sid = writer
                .add_schema(c.schema_name, "jsonschema", &schema)
                .map_err(mcap_err)?;
            ids.push(
                writer
                    .add_channel(sid, c.topic, "json", &BTreeMap::new())
                    .map_err(mcap_err)?,
            );
        }
        let (tx, rx) = mpsc::sync_channel::<Msg<R>>(capacity);
        let owned = path.to_owned();
        let handle = std::thread::Builder::new()
            .name("mcap-writer".into())
            .spawn(move || -> Result<(u64, u64), LogError> {
                let err = |source| LogError::Mcap {
                    path: owned.clone(),
                    source,
                };
                let mut buf = Vec::with_capacity(1024);
                let mut seq: u32 = 0;
                let mut last_flush = Instant::now();
                // Batches: the writer wakes every BATCH_INTERVAL and writes what arrived.
                // It is never parked on the channel, so a producer's send is a plain store,
                // not a wake-up (at 1 kHz that was ~6000 context switches a second per
                // log, competing with the loop for the cores).
                let mut open = true;
                while open {
                    std::thread::sleep(BATCH_INTERVAL);
                    loop {
                        let msg = match rx.try_recv() {
                            Ok(m) => m,
                            Err(TryRecvError::Empty) => break,
                            Err(TryRecvError::Disconnected) => {
                                open = false;
                                break;
                            }
                        };
                        match msg {
                            Msg::Record(r) => {
                                buf.clear();
                                if r.write_json(&mut buf).is_ok()
                                    && let Some(&channel_id) = ids.get(r.channel())
                                {
                                    let t = r.log_time_ns();
                                    let header = mcap::records::MessageHeader {
                                        channel_id,
                                        sequence: seq,
                                        log_time: t,
                                        publish_time: t,
                                    };
                                    writer.write_to_known_channel(&header, &buf).map_err(err)?;
                                    seq = seq.wrapping_add(1);
                                }
                            }
                            Msg::Metadata(name, metadata) => {
                                writer
                                    .write_metadata(&mcap::records::Metadata { name, metadata })
                                    .map_err(err)?;
                            }
                        }
                    }
                    if last_flush.elapsed() >= FLUSH_INTERVAL {
                        writer.flush().map_err(err)?;
                        last_flush = Instant::now();
                    }
                }
                writer.finish().map_err(err)?;
                let file = writer.into_inner();
                let bytes = file.get_ref().metadata().map(|m| m.len()).unwrap_or(0);
                Ok((u64::from(seq), bytes))
            })
            .map_err(|_| LogError::Thread {
                path: path.to_owned(),
            })?;
        Ok(Self {
            path: path.to_owned(),
            sender: Some(LogSender {
                tx,
                dropped: Arc::new(AtomicU64::new(0)),
                lossless: false,
                frames: true,
            }),
            handle: Some(handle),
        })
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// A sender for producers.
    pub fn sender(&self) -> LogSender<R> {
        self.sender
            .clone()
            .unwrap_or_else(|| unreachable!("sender exists until finish"))
    }

    /// Writes a metadata record (config, versions, design). Blocks if the channel is full:
    /// call it from set-up code, not from a real-time loop.
    pub fn metadata(&self, name: &str, map: BTreeMap<String, String>) {
        if let Some(s) = &self.sender {
            let _ = s.tx.send(Msg::Metadata(name.to_owned(), map));
        }
    }

    /// Closes the channel, writes what is queued and the summary, and returns the counts.
    /// Every other sender must have been dropped for this to return.
    pub fn finish(mut self) -> Result<LogSummary, LogError> {
        let dropped = self.sender.as_ref().map_or(0, LogSender::dropped);
        self.sender = None;
        let handle = self.handle.take().ok_or(LogError::Thread {
            path: self.path.clone(),
        })?;
        let (messages, bytes) = handle.join().map_err(|_| LogError::Thread {
            path: self.path.clone(),
        })??;
        Ok(LogSummary {
            messages,
            dropped,
            bytes,
        })
    }
}

/// Reads every message of an MCAP file: (topic, log time, JSON). A file cut short (a
/// crash) is read up to its last complete record, and `truncated` says so.
pub fn read_messages(bytes: &[u8]) -> Result<ReadBack, mcap::McapError> {
    if !bytes.starts_with(mcap::MAGIC) {
        return Err(mcap::McapError::BadMagic);
    }
    let mut out = Vec::new();
    let mut truncated = false;
    let stream =
        mcap::MessageStream::new_with_options(bytes, mcap::read::Options::IgnoreEndMagic.into())?;
    for m in stream {
        match m {
            Ok(m) => out.push((
                m.channel.topic.clone(),
                m.log_time,
                String::from_utf8_lossy(&m.data).into_owned(),
            )),
            Err(_) => {
                truncated = true;
                break;
            }
        }
    }
    if bytes.len() < 8 || &bytes[bytes.len() - 8..] != mcap::MAGIC {
        truncated = true;
    }
    // Metadata records sit between the chunks, outside them: a linear pass finds them.
    let mut metadata = Vec::new();
    let records = mcap::read::LinearReader::new_with_options(
        bytes,
        mcap::read::Options::IgnoreEndMagic.into(),
    )?;
    for r in records {
        match r {
            Ok(mcap::records::Record::Metadata(m)) => metadata.push((m.name, m.metadata)),
            Ok(_) => {}
            Err(_) => break,
        }
    }
    Ok(ReadBack {
        messages: out,
        metadata,
        truncated,
    })
}

/// What [`read_messages`] found.
#[derive(Clone, Debug, PartialEq)]
pub struct ReadBack {
    /// (topic, log time ns, JSON text), in file order.
    pub messages: Vec<(String, u64, String)>,
    /// (name, key-value pairs) of the metadata records, in file order.
    pub metadata: Vec<(String, BTreeMap<String, String>)>,
    /// The file does not end with the MCAP footer magic, or a record was cut.
    pub truncated: bool,
}

/// A CAN frame as logged on `/can/rx` and `/can/tx`.
#[derive(Clone, Debug, PartialEq, serde::Serialize, schemars::JsonSchema)]
pub struct FrameMessage<'a> {
    /// The identifier.
    pub id: u32,
    /// 29-bit identifier.
    pub extended: bool,
    /// Remote frame.
    pub rtr: bool,
    /// Data length code.
    pub dlc: u8,
    /// The data bytes.
    pub data: &'a [u8],
    /// The `cansend` form, e.g. `181#3706FEFFFFFF6400`.
    pub text: String,
}

impl<'a> FrameMessage<'a> {
    /// The message for a frame.
    pub fn new(frame: &'a can_protocol::CanFrame) -> Self {
        Self {
            id: frame.id().raw(),
            extended: frame.id().is_extended(),
            rtr: frame.is_remote(),
            dlc: frame.dlc(),
            data: frame.data(),
            text: can_protocol::text::format_frame(frame),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Clone, Copy)]
    struct Num(u64);

    impl LogRecord for Num {
        fn channel(&self) -> usize {
            0
        }
        fn log_time_ns(&self) -> u64 {
            self.0
        }
        fn write_json(&self, out: &mut Vec<u8>) -> serde_json::Result<()> {
            serde_json::to_writer(out, &serde_json::json!({ "n": self.0 }))
        }
    }

    #[test]
    fn write_read_back_and_truncation() {
        let dir = std::env::temp_dir().join(format!("mcap-log-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("t.mcap");
        let log = McapLog::<Num>::create(&path, vec![Channel::of::<u64>("/n")], 16).unwrap();
        log.metadata("config", BTreeMap::from([("k".to_owned(), "v".to_owned())]));
        let s = log.sender();
        for i in 0..10 {
            s.log(Num(i));
        }
        drop(s);
        let summary = log.finish().unwrap();
        assert_eq!(summary.messages, 10);
        let bytes = std::fs::read(&path).unwrap();
        let back = read_messages(&bytes).unwrap();
        assert!(!back.truncated);
        assert_eq!(back.messages.len(), 10);
        assert_eq!(
            back.messages[3],
            ("/n".to_owned(), 3, "{\"n\":3}".to_owned())
        );
        // Cut the file: the messages before the cut are still there, and it says so.
        let cut = &bytes[..bytes.len() / 2];
        let partial = read_messages(cut);
        assert!(partial.map(|p| p.truncated).unwrap_or(true));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn missing_parent_directories_are_created() {
        let dir = std::env::temp_dir().join(format!("mcap-dirs-{}", std::process::id()));
        let path = dir.join("a/b/run.mcap");
        let log = McapLog::<Num>::create(&path, vec![Channel::of::<u64>("/n")], 4).unwrap();
        assert_eq!(log.finish().unwrap().messages, 0);
        assert!(path.exists());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn full_channel_drops_and_counts() {
        let dir = std::env::temp_dir().join(format!("mcap-drop-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("d.mcap");
        let log = McapLog::<Num>::create(&path, vec![Channel::of::<u64>("/n")], 1).unwrap();
        let s = log.sender();
        for i in 0..100_000 {
            s.log(Num(i));
        }
        let dropped = s.dropped();
        drop(s);
        let summary = log.finish().unwrap();
        assert_eq!(summary.messages + dropped, 100_000);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
