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

pub use config::{LoggingConfig, OnLogError};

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

/// How far a simulation's clock runs ahead of the wall clock. A lockstep run stamps its
/// cycle's and its drive's records in virtual time, which runs far ahead of the wall
/// clock; what others stamp by the wall clock meanwhile (log lines, the tokio side's
/// records) is moved on by the lead its cycle last set, so that it falls in its place on
/// the run's timeline, and what comes after the run after its end. Zero until set: in
/// wall time a [`LeadClock`] is its [`LogClock`].
#[derive(Clone, Debug, Default)]
pub struct Lead(Arc<AtomicU64>);

impl Lead {
    /// The simulation's clock is now `lead` ahead of the wall clock.
    pub fn set(&self, lead: Duration) {
        self.0.store(
            lead.as_nanos().min(u128::from(u64::MAX)) as u64,
            Ordering::Relaxed,
        );
    }

    /// The lead last set.
    pub fn get(&self) -> Duration {
        Duration::from_nanos(self.0.load(Ordering::Relaxed))
    }
}

/// A [`LogClock`] for wall-clock instants, moved on by a simulation's [`Lead`].
#[derive(Clone, Debug)]
pub struct LeadClock {
    clock: LogClock,
    lead: Lead,
}

impl LeadClock {
    /// `clock`, moved on by `lead`.
    pub fn new(clock: LogClock, lead: Lead) -> Self {
        Self { clock, lead }
    }

    /// The wall-clock instant `t` on the log's timeline \[ns since the Unix epoch\].
    pub fn ns(&self, t: Instant) -> u64 {
        self.clock.ns(t) + self.lead.get().as_nanos() as u64
    }

    /// The lead it moves by (for the simulation to set).
    pub fn lead(&self) -> &Lead {
        &self.lead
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
    /// Writing the file failed (a full disk, a removed device, a file size limit).
    #[error("cannot write MCAP {}: {source}", path.display())]
    Write {
        /// The file.
        path: PathBuf,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// The writer thread panicked or could not start.
    #[error("MCAP writer thread for {} failed", path.display())]
    Thread {
        /// The file.
        path: PathBuf,
    },
}

impl LogError {
    /// An MCAP library error on `path`, an I/O error named as such (the library's own
    /// message for it does not say which).
    fn mcap(path: &Path, source: mcap::McapError) -> Self {
        match source {
            mcap::McapError::Io(source) => Self::Write {
                path: path.to_owned(),
                source,
            },
            source => Self::Mcap {
                path: path.to_owned(),
                source,
            },
        }
    }
}

enum Msg<R> {
    Record(R),
    Metadata(String, BTreeMap<String, String>),
}

/// When a log goes on in a new file (`logging.max_file_mb`, `max_file_s`, `keep_last`).
/// With neither bound the log is one file at the path given; with either, it is numbered
/// segments beside it ([`segment_path`]), each a complete, indexed MCAP with every
/// channel and every metadata record written so far.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Rotation {
    /// A segment ends once its file holds this many bytes (checked as chunks are
    /// written: a segment may pass it by up to one compressed chunk).
    pub max_bytes: Option<u64>,
    /// A segment ends before a message that would make the log times it holds span this
    /// much or more (from its earliest to its latest: producers' records reach the writer
    /// slightly out of time order).
    pub max_duration: Option<Duration>,
    /// Only the newest this many segments are kept; older ones are deleted.
    pub keep_last: Option<usize>,
}

impl Rotation {
    /// From the config keys `logging.max_file_mb` (1 MB = 10^6 bytes), `logging.max_file_s`
    /// and `logging.keep_last`; an error names the key and the value.
    pub fn from_keys(
        max_file_mb: Option<f64>,
        max_file_s: Option<f64>,
        keep_last: Option<usize>,
    ) -> Result<Self, String> {
        let positive = |key: &str, v: Option<f64>| match v {
            Some(x) if !(x.is_finite() && x > 0.0) => Err(format!(
                "logging.{key} = {x}: must be a positive number (leave it out for no bound)"
            )),
            _ => Ok(v),
        };
        let mb = positive("max_file_mb", max_file_mb)?;
        let s = positive("max_file_s", max_file_s)?;
        let rotation = Self {
            max_bytes: mb.map(|mb| (mb * 1e6).ceil() as u64),
            max_duration: s.map(Duration::from_secs_f64),
            keep_last,
        };
        match keep_last {
            Some(0) => Err("logging.keep_last = 0: keep at least the segment being written".into()),
            Some(n) if !rotation.splits() => Err(format!(
                "logging.keep_last = {n}: needs logging.max_file_mb or logging.max_file_s (without them the log is one file)"
            )),
            _ => Ok(rotation),
        }
    }

    /// The log is split into segments.
    pub fn splits(&self) -> bool {
        self.max_bytes.is_some() || self.max_duration.is_some()
    }
}

/// Segment `n` of the log at `path`: `runs/a.mcap` -> `runs/a.000.mcap`, `runs/a.001.mcap`.
pub fn segment_path(path: &Path, n: u32) -> PathBuf {
    let stem = path
        .file_stem()
        .map_or_else(|| "log".into(), |s| s.to_string_lossy().into_owned());
    path.with_file_name(format!("{stem}.{n:03}.mcap"))
}

/// The segments of the log at `path` that exist, in order: `a.000.mcap`, `a.001.mcap`, ...
/// (the oldest may have been deleted by [`Rotation::keep_last`]).
pub fn segments_of(path: &Path) -> Vec<PathBuf> {
    let stem = path
        .file_stem()
        .map_or_else(|| "log".into(), |s| s.to_string_lossy().into_owned());
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_owned(),
        _ => PathBuf::from("."),
    };
    let Ok(entries) = std::fs::read_dir(&dir) else {
        return Vec::new();
    };
    let mut found: Vec<(u32, PathBuf)> = entries
        .filter_map(Result::ok)
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            let n = name
                .strip_prefix(&stem)?
                .strip_prefix('.')?
                .strip_suffix(".mcap")?;
            (n.len() >= 3 && n.bytes().all(|b| b.is_ascii_digit()))
                .then(|| n.parse().ok())
                .flatten()
                .map(|n| (n, path.with_file_name(&name)))
        })
        .collect();
    found.sort();
    found.into_iter().map(|(_, p)| p).collect()
}

/// The first file of the log at `path` that exists already: the file itself or a segment
/// of it (another run's log, which a new one must not replace unasked).
pub fn existing_file(path: &Path) -> Option<PathBuf> {
    log_files(path).ok()?.into_iter().next()
}

/// Whether a log still writes, shared by its writer thread and whoever supervises it: a
/// write error (a full disk, a removed device) is seen here as soon as the writer meets it.
#[derive(Clone, Debug, Default)]
pub struct LogHealth(Arc<HealthInner>);

#[derive(Debug, Default)]
struct HealthInner {
    failed: AtomicBool,
    error: Mutex<Option<String>>,
}

impl LogHealth {
    /// The log has failed (one atomic load: cheap enough for every cycle).
    pub fn failed(&self) -> bool {
        self.0.failed.load(Ordering::Acquire)
    }

    /// What failed, naming the file.
    pub fn error(&self) -> Option<String> {
        self.0.error.lock().ok().and_then(|e| e.clone())
    }

    fn fail(&self, e: &LogError) {
        if let Ok(mut slot) = self.0.error.lock()
            && slot.is_none()
        {
            *slot = Some(e.to_string());
        }
        self.0.failed.store(true, Ordering::Release);
    }
}

/// What the writer did.
#[derive(Clone, Debug, PartialEq, Eq, Default)]
pub struct LogSummary {
    /// Messages written (in every segment, deleted ones included).
    pub messages: u64,
    /// Records dropped because the channel was full.
    pub dropped: u64,
    /// Records lost because the log had failed.
    pub lost: u64,
    /// Bytes written, in every file (deleted segments included).
    pub bytes: u64,
    /// The files that make up the log, in order (one, without rotation; the kept
    /// segments, with it).
    pub files: Vec<PathBuf>,
    /// The write error that ended the log, if one did: the files hold what was written
    /// before it (the last one possibly cut short, readable up to its last chunk).
    pub error: Option<String>,
}

/// The sending side; clone it for every producer.
pub struct LogSender<R> {
    tx: SyncSender<Msg<R>>,
    dropped: Arc<AtomicU64>,
    lossless: bool,
    frames: bool,
    /// Channels whose records this sender leaves out, one bit each.
    left_out: u64,
    /// The writer thread, woken by a lossless sender that finds the channel full.
    writer: std::thread::Thread,
}

impl<R> Clone for LogSender<R> {
    fn clone(&self) -> Self {
        Self {
            tx: self.tx.clone(),
            dropped: Arc::clone(&self.dropped),
            lossless: self.lossless,
            frames: self.frames,
            left_out: self.left_out,
            writer: self.writer.clone(),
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

    /// A sender that leaves the records of `channel` (an index into the channel list the
    /// log was created with) out, as [`LogSender::frames`] does frames: a topic that is
    /// not wanted (`logging.plant_events = false`) costs nothing to write.
    pub fn leave_out(mut self, channel: usize) -> Self {
        assert!(
            channel < 64,
            "channel {channel}: at most 64 channels can be left out"
        );
        self.left_out |= 1 << channel;
        self
    }

    /// Hands a record to the writer; drops and counts it if the channel is full (unless
    /// [`LogSender::lossless`]: then it waits). Frame records of a sender without
    /// [`LogSender::frames`], and records of a channel it leaves out
    /// ([`LogSender::leave_out`]), are left out, not counted.
    pub fn log(&self, r: R) {
        let c = r.channel();
        if (!self.frames && r.is_frame()) || (c < 64 && self.left_out & (1 << c) != 0) {
            return;
        }
        if self.lossless {
            let sent = match self.tx.try_send(Msg::Record(r)) {
                Ok(()) => Ok(()),
                Err(TrySendError::Full(m)) => {
                    // The writer may be between batches: wake it rather than wait out
                    // its interval with a full channel.
                    self.writer.unpark();
                    self.tx.send(m).map_err(|_| ())
                }
                Err(TrySendError::Disconnected(_)) => Err(()),
            };
            if sent.is_err() {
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

/// A file below the MCAP writer that counts how far it reaches: the segment's size.
struct Counted {
    file: BufWriter<File>,
    pos: u64,
    /// The furthest byte written, shared with the [`Segment`] (the MCAP writer owns this).
    len: Arc<AtomicU64>,
    /// Writes past this many bytes fail as on a full disk (`u64::MAX` but in tests).
    limit: u64,
}

impl Write for Counted {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        if self.pos.saturating_add(buf.len() as u64) > self.limit {
            return Err(std::io::Error::from_raw_os_error(libc::ENOSPC));
        }
        let n = self.file.write(buf)?;
        self.pos += n as u64;
        self.len.fetch_max(self.pos, Ordering::Relaxed);
        Ok(n)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.file.flush()
    }
}

impl Seek for Counted {
    fn seek(&mut self, to: SeekFrom) -> std::io::Result<u64> {
        self.pos = self.file.seek(to)?;
        self.len.fetch_max(self.pos, Ordering::Relaxed);
        Ok(self.pos)
    }
}

/// One file of the log being written.
struct Segment {
    path: PathBuf,
    writer: mcap::Writer<Counted>,
    ids: Vec<u16>,
    /// Bytes written to it so far (the chunk in progress not yet among them).
    len: Arc<AtomicU64>,
    /// The earliest and latest log times it holds \[ns\]; `None` while it holds none.
    span_ns: Option<(u64, u64)>,
}

/// How an MCAP's chunks are compressed (`logging.compression`). Every MCAP reader reads
/// all three.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Compression {
    /// zstd at level 1 (the default): the records' JSON in about a ninth of its size.
    #[default]
    Zstd,
    /// LZ4: larger files than zstd's for about 5 % fewer writer instructions.
    Lz4,
    /// None: files about twelve times the size for about 7 % less CPU a run (the writers'
    /// instructions a third fewer, most of it taken back by the kernel copying the larger
    /// files): for a sweep's runs, each read once and deleted.
    None,
}

/// How every MCAP of hil-can is written, `library` naming the writer in its header.
fn write_options(library: &str, compression: Compression) -> mcap::WriteOptions {
    mcap::WriteOptions::new()
        .compression(match compression {
            Compression::Zstd => Some(mcap::Compression::Zstd),
            Compression::Lz4 => Some(mcap::Compression::Lz4),
            Compression::None => None,
        })
        // Level 1 (zstd; LZ4's fastest too): the same size as zstd's default level 3 on
        // these records (JSON of numbers) and a third less writer time, which a lockstep
        // run waits for.
        .compression_level(1)
        .compression_threads(0)
        .chunk_size(Some(256 * 1024))
        .library(library)
}

/// Creates `path` (and its missing parent directories) as an MCAP with `channels`.
fn open_segment(
    path: &Path,
    channels: &[Channel],
    limit: u64,
    compression: Compression,
) -> Result<Segment, LogError> {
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
    let mcap_err = |source| LogError::mcap(path, source);
    let len = Arc::new(AtomicU64::new(0));
    let mut writer = write_options(concat!("hil-can ", env!("CARGO_PKG_VERSION")), compression)
        .create(Counted {
            file: BufWriter::new(file),
            pos: 0,
            len: Arc::clone(&len),
            limit,
        })
        .map_err(mcap_err)?;
    let mut ids = Vec::with_capacity(channels.len());
    for c in channels {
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
    Ok(Segment {
        path: path.to_owned(),
        writer,
        ids,
        len,
        span_ns: None,
    })
}

impl Segment {
    /// Writes the summary and the footer: a complete file. Returns its size.
    fn finish(mut self) -> Result<u64, LogError> {
        let path = self.path.clone();
        self.writer
            .finish()
            .map_err(|source| LogError::mcap(&path, source))?;
        let mut counted = self.writer.into_inner();
        counted.file.flush().map_err(|source| LogError::Write {
            path: self.path.clone(),
            source,
        })?;
        Ok(self.len.load(Ordering::Relaxed))
    }
}

/// The writer thread's state: the open segment and what rotation needs.
struct Writer {
    base: PathBuf,
    channels: Vec<Channel>,
    rotation: Rotation,
    compression: Compression,
    segment: Option<Segment>,
    next_segment: u32,
    /// The segments kept (oldest first), the open one last.
    files: std::collections::VecDeque<PathBuf>,
    /// Every metadata record so far: each new segment starts with them.
    metadata: Vec<(String, BTreeMap<String, String>)>,
    messages: u64,
    bytes: u64,
    /// The next sequence number of each channel (per channel, as MCAP readers expect).
    seq: Vec<u32>,
    /// Each file's size limit, past which writes fail (`u64::MAX` but in tests).
    limit: u64,
}

impl Writer {
    fn err(&self, source: mcap::McapError) -> LogError {
        let path = self.segment.as_ref().map_or(&self.base, |s| &s.path);
        LogError::mcap(path, source)
    }

    /// Opens the next file (segment `n`, or the one file without rotation), with every
    /// metadata record so far, and deletes segments beyond `keep_last`.
    fn open_next(&mut self) -> Result<(), LogError> {
        let path = if self.rotation.splits() {
            segment_path(&self.base, self.next_segment)
        } else {
            self.base.clone()
        };
        self.next_segment += 1;
        let mut seg = open_segment(&path, &self.channels, self.limit, self.compression)?;
        for (name, map) in &self.metadata {
            seg.writer
                .write_metadata(&mcap::records::Metadata {
                    name: name.clone(),
                    metadata: map.clone(),
                })
                .map_err(|source| LogError::mcap(&path, source))?;
        }
        self.segment = Some(seg);
        self.files.push_back(path);
        if let Some(keep) = self.rotation.keep_last {
            while self.files.len() > keep.max(1) {
                if let Some(old) = self.files.pop_front() {
                    // Already gone (someone moved it away) is as good as deleted.
                    let _ = std::fs::remove_file(old);
                }
            }
        }
        Ok(())
    }

    /// Ends the open segment, complete.
    fn close(&mut self) -> Result<(), LogError> {
        if let Some(seg) = self.segment.take() {
            self.bytes += seg.finish()?;
        }
        Ok(())
    }

    fn record<R: LogRecord>(&mut self, r: &R, buf: &mut Vec<u8>) -> Result<(), LogError> {
        buf.clear();
        if r.write_json(buf).is_err() {
            return Ok(());
        }
        let t = r.log_time_ns();
        let span = self.segment.as_ref().and_then(|s| s.span_ns);
        // Checked both ways: a record stamped before the segment's earliest (another
        // producer's, queued a little later) widens the span as much as a late one.
        let late = matches!(
            (self.rotation.max_duration, span),
            (Some(max), Some((lo, hi))) if hi.max(t) - lo.min(t) >= max.as_nanos() as u64
        );
        // The size is checked per message, not per batch: a producer that keeps the
        // channel full (a lockstep run) makes one batch of its whole run. A segment ends
        // before a message, so none is empty.
        if span.is_some() && (late || self.full()) {
            self.close()?;
            self.open_next()?;
        }
        let Some(seg) = self.segment.as_mut() else {
            return Ok(());
        };
        let Some(&channel_id) = seg.ids.get(r.channel()) else {
            return Ok(());
        };
        let seq = self.seq[r.channel()];
        seg.span_ns = Some(
            seg.span_ns
                .map_or((t, t), |(lo, hi)| (lo.min(t), hi.max(t))),
        );
        let header = mcap::records::MessageHeader {
            channel_id,
            sequence: seq,
            log_time: t,
            publish_time: t,
        };
        if let Err(e) = seg.writer.write_to_known_channel(&header, buf) {
            return Err(self.err(e));
        }
        self.seq[r.channel()] = seq.wrapping_add(1);
        self.messages += 1;
        Ok(())
    }

    fn metadata(&mut self, name: String, map: BTreeMap<String, String>) -> Result<(), LogError> {
        if let Some(seg) = self.segment.as_mut()
            && let Err(e) = seg.writer.write_metadata(&mcap::records::Metadata {
                name: name.clone(),
                metadata: map.clone(),
            })
        {
            return Err(self.err(e));
        }
        self.metadata.push((name, map));
        Ok(())
    }

    /// Finishes the chunk in progress: a crash keeps everything up to here. (A segment
    /// that reached its size ends before the next message, in [`Writer::record`], so none
    /// is left empty.)
    fn flush(&mut self) -> Result<(), LogError> {
        let Some(seg) = self.segment.as_mut() else {
            return Ok(());
        };
        if let Err(e) = seg.writer.flush() {
            return Err(self.err(e));
        }
        Ok(())
    }

    /// Whether the open segment has reached its size (its chunks written so far).
    fn full(&self) -> bool {
        match (self.rotation.max_bytes, self.segment.as_ref()) {
            (Some(max), Some(seg)) => seg.len.load(Ordering::Relaxed) >= max,
            _ => false,
        }
    }
}

/// An MCAP log being written by its own thread.
pub struct McapLog<R> {
    path: PathBuf,
    sender: Option<LogSender<R>>,
    health: LogHealth,
    handle: Option<JoinHandle<LogSummary>>,
}

impl<R: LogRecord> McapLog<R> {
    /// Creates `path` and any missing parent directories (an error names it if that fails)
    /// and starts the writer thread: one file, never rotated.
    pub fn create(path: &Path, channels: Vec<Channel>, capacity: usize) -> Result<Self, LogError> {
        Self::create_with(
            path,
            channels,
            capacity,
            Rotation::default(),
            Compression::default(),
        )
    }

    /// [`McapLog::create`], split into segments by `rotation` (when it [`Rotation::splits`])
    /// and its chunks compressed by `compression`: the first segment is created now, so an
    /// unwritable place is an error here.
    pub fn create_with(
        path: &Path,
        channels: Vec<Channel>,
        capacity: usize,
        rotation: Rotation,
        compression: Compression,
    ) -> Result<Self, LogError> {
        Self::start(
            path,
            channels,
            capacity,
            rotation,
            compression,
            u64::MAX,
            BATCH_INTERVAL,
        )
    }

    fn start(
        path: &Path,
        channels: Vec<Channel>,
        capacity: usize,
        rotation: Rotation,
        compression: Compression,
        limit: u64,
        batch: Duration,
    ) -> Result<Self, LogError> {
        let mut w = Writer {
            base: path.to_owned(),
            seq: vec![0; channels.len()],
            channels,
            rotation,
            compression,
            segment: None,
            next_segment: 0,
            files: std::collections::VecDeque::new(),
            metadata: Vec::new(),
            messages: 0,
            bytes: 0,
            limit,
        };
        w.open_next()?;
        Self::spawn(path, Dest::File(Box::new(w)), capacity, batch)
    }

    /// A log that writes no file: its records and metadata go to `tap`, on the writer
    /// thread, with everything else as for a file (senders, `lossless`, `frames`,
    /// `leave_out`, `finish` with its counts; no bytes, no files). `name` names it in
    /// errors.
    pub fn tap(name: &Path, capacity: usize, tap: Box<dyn Tap<R>>) -> Result<Self, LogError> {
        Self::spawn(
            name,
            Dest::Tap { tap, messages: 0 },
            capacity,
            BATCH_INTERVAL,
        )
    }

    fn spawn(
        path: &Path,
        dest: Dest<R>,
        capacity: usize,
        batch: Duration,
    ) -> Result<Self, LogError> {
        let (tx, rx) = mpsc::sync_channel::<Msg<R>>(capacity);
        let health = LogHealth::default();
        let thread_health = health.clone();
        let handle = std::thread::Builder::new()
            .name("mcap-writer".into())
            .spawn(move || write_loop(dest, &rx, &thread_health, batch))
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
                left_out: 0,
                writer: handle.thread().clone(),
            }),
            health,
            handle: Some(handle),
        })
    }

    /// The path given (without rotation, the file; with it, the base of the segments'
    /// names).
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// A sender for producers.
    pub fn sender(&self) -> LogSender<R> {
        self.sender
            .clone()
            .unwrap_or_else(|| unreachable!("sender exists until finish"))
    }

    /// Whether the log still writes.
    pub fn health(&self) -> LogHealth {
        self.health.clone()
    }

    /// Writes a metadata record (config, versions, design). Blocks if the channel is full:
    /// call it from set-up code, not from a real-time loop.
    pub fn metadata(&self, name: &str, map: BTreeMap<String, String>) {
        if let Some(s) = &self.sender {
            let _ = s.tx.send(Msg::Metadata(name.to_owned(), map));
        }
    }

    /// Closes the channel, writes what is queued and the summary, and returns the counts.
    /// Every other sender must have been dropped for this to return. A write error is not
    /// an error here: it is in the summary (`error`), beside what was written before it.
    pub fn finish(mut self) -> Result<LogSummary, LogError> {
        let dropped = self.sender.as_ref().map_or(0, LogSender::dropped);
        self.sender = None;
        let handle = self.handle.take().ok_or(LogError::Thread {
            path: self.path.clone(),
        })?;
        // The writer need not sleep out its batch interval to see the channel closed.
        handle.thread().unpark();
        let mut summary = handle.join().map_err(|_| LogError::Thread {
            path: self.path.clone(),
        })?;
        summary.dropped = dropped;
        Ok(summary)
    }
}

/// The writer thread: batches every `batch` ([`BATCH_INTERVAL`]), a chunk at least every
/// [`FLUSH_INTERVAL`], rotation between batches. After a write error it writes nothing
/// more but goes on taking records (a lossless producer must never wait on a dead
/// writer), counting them lost.
fn write_loop<R: LogRecord>(
    mut w: Dest<R>,
    rx: &mpsc::Receiver<Msg<R>>,
    health: &LogHealth,
    batch: Duration,
) -> LogSummary {
    let mut buf = Vec::with_capacity(1024);
    let mut last_flush = Instant::now();
    let mut lost = 0u64;
    let mut failed: Option<LogError> = None;
    // The writer wakes every BATCH_INTERVAL and writes what arrived. It is never parked on
    // the channel, so a producer's send is a plain store, not a wake-up (at 1 kHz that was
    // ~6000 context switches a second per log, competing with the loop for the cores).
    // `finish` and a lossless sender facing a full channel unpark it early.
    let mut open = true;
    while open {
        std::thread::park_timeout(batch);
        loop {
            let msg = match rx.try_recv() {
                Ok(m) => m,
                Err(TryRecvError::Empty) => break,
                Err(TryRecvError::Disconnected) => {
                    open = false;
                    break;
                }
            };
            if failed.is_some() {
                if matches!(msg, Msg::Record(_)) {
                    lost += 1;
                }
                continue;
            }
            let r = match msg {
                Msg::Record(r) => w.record(&r, &mut buf),
                Msg::Metadata(name, map) => w.metadata(name, map),
            };
            if let Err(e) = r {
                health.fail(&e);
                failed = Some(e);
                lost += 1;
            }
        }
        if failed.is_none() && last_flush.elapsed() >= FLUSH_INTERVAL {
            if let Err(e) = w.flush() {
                health.fail(&e);
                failed = Some(e);
            }
            last_flush = Instant::now();
        }
    }
    if failed.is_none()
        && let Err(e) = w.close()
    {
        health.fail(&e);
        failed = Some(e);
    }
    let (messages, bytes, files) = match w {
        Dest::File(mut w) => {
            if failed.is_some() {
                // As far as the filesystem allows: the summary may not fit, the chunks
                // before the error stay readable.
                if let Some(seg) = w.segment.take() {
                    let len = Arc::clone(&seg.len);
                    let _ = seg.finish();
                    w.bytes += len.load(Ordering::Relaxed);
                }
            }
            (w.messages, w.bytes, w.files.into_iter().collect())
        }
        Dest::Tap { messages, .. } => (messages, 0, Vec::new()),
    };
    LogSummary {
        messages,
        dropped: 0,
        lost,
        bytes,
        files,
        error: failed.map(|e| e.to_string()),
    }
}

/// Where the writer thread puts what it takes: a file (its segments), or a [`Tap`].
enum Dest<R> {
    File(Box<Writer>),
    Tap { tap: Box<dyn Tap<R>>, messages: u64 },
}

impl<R: LogRecord> Dest<R> {
    fn record(&mut self, r: &R, buf: &mut Vec<u8>) -> Result<(), LogError> {
        match self {
            Self::File(w) => w.record(r, buf),
            Self::Tap { tap, messages } => {
                tap.record(r);
                *messages += 1;
                Ok(())
            }
        }
    }

    fn metadata(&mut self, name: String, map: BTreeMap<String, String>) -> Result<(), LogError> {
        match self {
            Self::File(w) => w.metadata(name, map),
            Self::Tap { tap, .. } => {
                tap.metadata(&name, &map);
                Ok(())
            }
        }
    }

    fn flush(&mut self) -> Result<(), LogError> {
        match self {
            Self::File(w) => w.flush(),
            Self::Tap { .. } => Ok(()),
        }
    }

    fn close(&mut self) -> Result<(), LogError> {
        match self {
            Self::File(w) => w.close(),
            Self::Tap { .. } => Ok(()),
        }
    }
}

/// Reads every message of an MCAP file: (topic, log time, JSON). A file cut short (a
/// crash) is read up to its last complete record, and `truncated` says so.
pub fn read_messages(bytes: &[u8]) -> Result<ReadBack, mcap::McapError> {
    read_back(|each| visit_messages(bytes, each))
}

/// Every message a visit hands over, kept as a [`ReadBack`].
fn read_back<E>(
    visit: impl FnOnce(&mut dyn FnMut(&str, u64, &[u8])) -> Result<Visited, E>,
) -> Result<ReadBack, E> {
    let mut messages = Vec::new();
    let Visited {
        metadata,
        truncated,
    } = visit(&mut |topic, at, data| {
        messages.push((
            topic.to_owned(),
            at,
            String::from_utf8_lossy(data).into_owned(),
        ));
    })?;
    Ok(ReadBack {
        messages,
        metadata,
        truncated,
    })
}

/// What [`visit_messages`] and [`visit_log`] found besides the messages.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Visited {
    /// (name, key-value pairs) of the metadata records, in file order.
    pub metadata: Vec<(String, BTreeMap<String, String>)>,
    /// The file does not end with the MCAP footer magic, or a record was cut.
    pub truncated: bool,
}

/// Hands every message of an MCAP file to `each` (topic, log time, data), in file order,
/// holding none of them: a reader that keeps what it parses of a long log, not its JSON.
/// A file cut short is read up to its last complete record, and `truncated` says so.
pub fn visit_messages(
    bytes: &[u8],
    each: &mut dyn FnMut(&str, u64, &[u8]),
) -> Result<Visited, mcap::McapError> {
    let streamed = stream_messages(&mut &bytes[..], bytes.len(), each).map_err(|e| match e {
        StreamError::Io(e) => mcap::McapError::Io(e),
        StreamError::Mcap(e) | StreamError::Sink(e) => e,
    })?;
    Ok(streamed.visited(bytes.ends_with(mcap::MAGIC)))
}

/// Why [`stream_records`] stopped before its input's end.
#[derive(Debug)]
enum StreamError {
    /// The input could not be read.
    Io(std::io::Error),
    /// It is not an MCAP: it does not begin with the magic.
    Mcap(mcap::McapError),
    /// What the records were handed to failed (a recovered log's writer).
    Sink(mcap::McapError),
}

/// What [`stream_messages`] found besides the messages.
struct Streamed {
    metadata: Vec<(String, BTreeMap<String, String>)>,
    /// The data section ended with its data end record, every record before it whole.
    data_end: bool,
}

impl Streamed {
    /// With whether the file ends with the footer's magic, which the stream does not read.
    fn visited(self, end_magic: bool) -> Visited {
        Visited {
            metadata: self.metadata,
            truncated: !(self.data_end && end_magic),
        }
    }
}

/// [`stream_records`]' messages handed to `each` (topic, log time, data), its metadata
/// kept.
fn stream_messages(
    input: &mut dyn std::io::Read,
    len: usize,
    each: &mut dyn FnMut(&str, u64, &[u8]),
) -> Result<Streamed, StreamError> {
    let mut metadata = Vec::new();
    let data_end = stream_records(input, len, &mut |item| {
        match item {
            Item::Message(m) => each(&m.channel.topic, m.log_time, &m.data),
            Item::Metadata(m) => metadata.push((m.name, m.metadata)),
        }
        Ok(())
    })?;
    Ok(Streamed { metadata, data_end })
}

/// A record of an MCAP's data section that [`stream_records`] hands on.
enum Item<'a> {
    /// A message, with its channel (and the channel's schema).
    Message(mcap::Message<'a>),
    /// A metadata record.
    Metadata(mcap::records::Metadata),
}

/// Reads the MCAP magic that begins `input`: anything else, a shorter input included, is
/// not an MCAP.
fn expect_magic(input: &mut dyn std::io::Read) -> Result<(), StreamError> {
    let mut magic = [0u8; 8];
    match input.read_exact(&mut magic) {
        Ok(()) if magic == *mcap::MAGIC => Ok(()),
        Err(e) if e.kind() != std::io::ErrorKind::UnexpectedEof => Err(StreamError::Io(e)),
        _ => Err(StreamError::Mcap(mcap::McapError::BadMagic)),
    }
}

/// Reads the data section of the MCAP in `input` as it comes (a buffer of a chunk or so,
/// never the file), handing each message and metadata record to `each` in file order.
/// Schemas and channels are checked as `mcap::MessageStream` checks them. A record cut
/// short or malformed ends the stream there; whether the data section ended whole, with
/// its data end record, is returned. No record is longer than the input's `len` bytes and
/// no read asks for more than is left of them: a corrupt length is a malformed record,
/// not an allocation of what it claims.
fn stream_records(
    input: &mut dyn std::io::Read,
    len: usize,
    each: &mut dyn FnMut(Item<'_>) -> Result<(), mcap::McapError>,
) -> Result<bool, StreamError> {
    use mcap::records::{Record, op};
    use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};
    expect_magic(input)?;
    let mut reader = LinearReader::new_with_options(
        LinearReaderOptions::default()
            .with_skip_start_magic(true)
            .with_skip_end_magic(true)
            .with_record_length_limit(len),
    );
    let mut channels = mcap::read::ChannelAccumulator::default();
    let mut left = len.saturating_sub(mcap::MAGIC.len());
    while let Some(event) = reader.next_event() {
        let record = match event {
            Ok(LinearReadEvent::ReadRequest(need)) => {
                let want = need.min(left);
                let n = loop {
                    if want == 0 {
                        break 0;
                    }
                    match input.read(reader.insert(want)) {
                        Ok(n) => break n,
                        Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                        Err(e) => return Err(StreamError::Io(e)),
                    }
                };
                left -= n;
                reader.notify_read(n);
                continue;
            }
            Ok(LinearReadEvent::Record { opcode, data }) => {
                if opcode == op::DATA_END {
                    return Ok(true);
                }
                mcap::parse_record(opcode, data)
            }
            Err(e) => Err(e),
        };
        // A record cut short or malformed: what came before it stands.
        let item = match record {
            Ok(Record::Schema { header, data }) => {
                match channels.add_schema_from_slice(header, &data) {
                    Ok(()) => continue,
                    Err(_) => break,
                }
            }
            Ok(Record::Channel(c)) => match channels.add_channel(c) {
                Ok(()) => continue,
                Err(_) => break,
            },
            Ok(Record::Message { header, data }) => match channels.get(header.channel_id) {
                Some(channel) => Item::Message(mcap::Message {
                    channel,
                    sequence: header.sequence,
                    log_time: header.log_time,
                    publish_time: header.publish_time,
                    data,
                }),
                None => break,
            },
            Ok(Record::Metadata(m)) => Item::Metadata(m),
            Ok(_) => continue,
            Err(_) => break,
        };
        each(item).map_err(StreamError::Sink)?;
    }
    Ok(false)
}

/// Why [`read_log`] could not read a log.
#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    /// Neither the file nor any segment of it exists, or one could not be read.
    #[error("cannot read {}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// An output file (a recovered log) could not be written.
    #[error("cannot write {}: {source}", path.display())]
    Write {
        /// The file.
        path: PathBuf,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// The file is not an MCAP.
    #[error("{} is not an MCAP file: {source}", path.display())]
    NotMcap {
        /// The file.
        path: PathBuf,
        /// Why.
        #[source]
        source: mcap::McapError,
    },
    /// Asked to stop ([`recover_until`]) before the end: no output was written.
    #[error("stopped before the end: {} not written", path.display())]
    Stopped {
        /// The output that was not written.
        path: PathBuf,
    },
}

/// Reads the log at `path` as one: the file itself, or, where it does not exist, its
/// segments ([`segments_of`]) in order, their messages one after the other and each
/// metadata record once. `truncated` if any file was cut short.
pub fn read_log(path: &Path) -> Result<ReadBack, ReadError> {
    read_back(|each| visit_log(path, each))
}

/// [`read_log`] as [`visit_messages`]: each message of the log at `path` (the file, or its
/// segments one after the other) handed to `each`, each file read as a stream: about a
/// megabyte of it in memory at a time, however long the log.
pub fn visit_log(
    path: &Path,
    each: &mut dyn FnMut(&str, u64, &[u8]),
) -> Result<Visited, ReadError> {
    let mut all = Visited::default();
    for f in log_files(path)? {
        let io = |source| ReadError::Io {
            path: f.clone(),
            source,
        };
        let mut file = File::open(&f).map_err(io)?;
        let len = file.metadata().map_err(io)?.len();
        // A chunk or so in memory at a time, not the file.
        let mut input = std::io::BufReader::with_capacity(1 << 20, &file);
        let streamed =
            stream_messages(&mut input, usize::try_from(len).unwrap_or(usize::MAX), each).map_err(
                |e| match e {
                    StreamError::Io(source) => io(source),
                    StreamError::Mcap(source) | StreamError::Sink(source) => ReadError::NotMcap {
                        path: f.clone(),
                        source,
                    },
                },
            )?;
        let one = streamed.visited(ends_with_magic(&mut file, len).map_err(io)?);
        for m in one.metadata {
            // Each segment repeats the metadata written before it.
            if !all.metadata.contains(&m) {
                all.metadata.push(m);
            }
        }
        all.truncated |= one.truncated;
    }
    Ok(all)
}

/// Whether `file`, `len` bytes long, ends with the MCAP magic (its last 8 bytes).
fn ends_with_magic(file: &mut File, len: u64) -> std::io::Result<bool> {
    use std::io::Read;
    if len < 16 {
        return Ok(false);
    }
    file.seek(SeekFrom::Start(len - 8))?;
    let mut tail = [0u8; 8];
    file.read_exact(&mut tail)?;
    Ok(tail == *mcap::MAGIC)
}

/// The files of the log at `path`: the file itself, or where it does not exist its
/// segments in order; neither is an error naming the file.
pub fn log_files(path: &Path) -> Result<Vec<PathBuf>, ReadError> {
    if path.exists() {
        return Ok(vec![path.to_owned()]);
    }
    let segments = segments_of(path);
    if segments.is_empty() {
        return Err(ReadError::Io {
            path: path.to_owned(),
            source: std::io::Error::new(
                std::io::ErrorKind::NotFound,
                format!(
                    "no such file, nor segments of it ({})",
                    segment_path(path, 0).display()
                ),
            ),
        });
    }
    Ok(segments)
}

/// What [`recover`] wrote.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize)]
pub struct Recovered {
    /// Messages copied: every whole message the input had.
    pub messages: u64,
    /// Metadata records copied.
    pub metadata: u64,
    /// The input was cut short (else it was complete already, and is copied as it is).
    pub input_truncated: bool,
    /// Size of the output \[bytes\].
    pub bytes: u64,
}

/// Rewrites the MCAP `input`, cut short by a crash (SIGKILL, power loss), as a complete,
/// indexed MCAP at `output`: every whole message it had, on its channels and schemas with
/// their ids, log and publish times and sequence numbers, and its metadata. The output is
/// created new: an existing file is an error. It is written as `OUTPUT.partial` and takes
/// its name when whole: a recovery that fails leaves no output.
pub fn recover(input: &Path, output: &Path) -> Result<Recovered, ReadError> {
    recover_until(input, output, &|| false)
}

/// Where a file that takes `path`'s name only when whole is written meanwhile:
/// `PATH.partial`, beside it (so that the rename is within one file system).
pub fn partial_path(path: &Path) -> PathBuf {
    let mut name = path.as_os_str().to_owned();
    name.push(".partial");
    PathBuf::from(name)
}

/// [`recover`], which stops when `stop` says so (it is asked before each record: a
/// signal's flag), with no output written ([`ReadError::Stopped`]).
pub fn recover_until(
    input: &Path,
    output: &Path,
    stop: &dyn Fn() -> bool,
) -> Result<Recovered, ReadError> {
    let partial = partial_path(output);
    if output.exists() {
        return Err(ReadError::Write {
            path: output.to_owned(),
            source: std::io::Error::from_raw_os_error(libc::EEXIST),
        });
    }
    let r = recover_into(input, output, &partial, stop);
    match &r {
        Ok(_) => std::fs::rename(&partial, output).map_err(|source| ReadError::Write {
            path: output.to_owned(),
            source,
        })?,
        Err(_) => {
            let _ = std::fs::remove_file(&partial);
        }
    }
    r
}

/// [`recover_until`]'s work, into `partial`; errors name `output`.
fn recover_into(
    input: &Path,
    output: &Path,
    partial: &Path,
    stop: &dyn Fn() -> bool,
) -> Result<Recovered, ReadError> {
    let in_err = |source| ReadError::Io {
        path: input.to_owned(),
        source,
    };
    let not_mcap = |source| ReadError::NotMcap {
        path: input.to_owned(),
        source,
    };
    let write_err = |source| ReadError::Write {
        path: output.to_owned(),
        source,
    };
    let out_err = |source: mcap::McapError| match source {
        mcap::McapError::Io(source) => write_err(source),
        other => write_err(std::io::Error::other(other)),
    };
    let stream_err = |e| match e {
        StreamError::Io(e) => in_err(e),
        StreamError::Mcap(e) => not_mcap(e),
        StreamError::Sink(e) => out_err(e),
    };
    let mut source = File::open(input).map_err(in_err)?;
    let len = source.metadata().map_err(in_err)?.len();
    // Not an MCAP: an error before an output exists.
    expect_magic(&mut source).map_err(stream_err)?;
    source.seek(SeekFrom::Start(0)).map_err(in_err)?;
    let file = std::fs::OpenOptions::new()
        .write(true)
        .create(true)
        .truncate(true)
        .open(partial)
        .map_err(write_err)?;
    let mut w = write_options(
        concat!("hil-can ", env!("CARGO_PKG_VERSION"), " (recovered)"),
        Compression::default(),
    )
    .create(BufWriter::new(file))
    .map_err(out_err)?;
    let (mut messages, mut metadata) = (0, 0);
    let mut stopped = false;
    // Read as a stream, a chunk or so at a time: a long run's log is not held.
    let mut reader = std::io::BufReader::with_capacity(1 << 20, &source);
    let streamed = stream_records(
        &mut reader,
        usize::try_from(len).unwrap_or(usize::MAX),
        &mut |item| {
            if stop() {
                stopped = true;
                return Err(mcap::McapError::Io(std::io::Error::from(
                    std::io::ErrorKind::Interrupted,
                )));
            }
            match item {
                Item::Message(m) => {
                    w.write(&m)?;
                    messages += 1;
                }
                Item::Metadata(m) => {
                    w.write_metadata(&m)?;
                    metadata += 1;
                }
            }
            Ok(())
        },
    );
    if stopped {
        return Err(ReadError::Stopped {
            path: output.to_owned(),
        });
    }
    let data_end = streamed.map_err(stream_err)?;
    let truncated = !(data_end && ends_with_magic(&mut source, len).map_err(in_err)?);
    w.finish().map_err(out_err)?;
    let mut file = w.into_inner();
    file.flush().map_err(write_err)?;
    let size = file.get_ref().metadata().map_or(0, |m| m.len());
    Ok(Recovered {
        messages,
        metadata,
        input_truncated: truncated,
        bytes: size,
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
        let log =
            McapLog::<Num>::create(&path, vec![Channel::of::<u64>("/n", "test.N")], 16).unwrap();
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

    /// A log at `path` of the numbers 0..`n` on one channel, compressed by `c`, with one
    /// metadata record; its bytes.
    fn numbers_log(path: &Path, c: Compression, n: u64) -> Vec<u8> {
        let ch = vec![Channel::of::<u64>("/n", "test.N")];
        let log = McapLog::<Num>::create_with(path, ch, 1 << 12, Rotation::default(), c).unwrap();
        log.metadata("config", BTreeMap::from([("k".to_owned(), "v".to_owned())]));
        let s = log.sender().lossless();
        for i in 0..n {
            s.log(Num(i));
        }
        drop(s);
        log.finish().unwrap();
        std::fs::read(path).unwrap()
    }

    /// What the mcap crate's reader of a whole file in memory finds in `bytes`: the messages
    /// up to the first error, the top-level metadata records, and whether it was cut.
    fn read_whole(bytes: &[u8]) -> Option<ReadBack> {
        if !bytes.starts_with(mcap::MAGIC) {
            return None;
        }
        let opts = mcap::read::Options::IgnoreEndMagic.into();
        let mut back = ReadBack {
            messages: vec![],
            metadata: vec![],
            truncated: !bytes.ends_with(mcap::MAGIC),
        };
        for m in mcap::MessageStream::new_with_options(bytes, opts).unwrap() {
            let Ok(m) = m else {
                back.truncated = true;
                break;
            };
            let text = String::from_utf8(m.data.to_vec()).unwrap();
            back.messages
                .push((m.channel.topic.clone(), m.log_time, text));
        }
        for r in mcap::read::LinearReader::new_with_options(bytes, opts).unwrap() {
            match r {
                Ok(mcap::records::Record::Metadata(m)) => back.metadata.push((m.name, m.metadata)),
                Ok(_) => {}
                Err(_) => break,
            }
        }
        Some(back)
    }

    /// A log read from its file as a stream finds what reading the whole file into memory
    /// finds, whole and cut anywhere: the same messages, metadata and truncation.
    #[test]
    fn a_log_streamed_from_its_file_reads_as_the_whole_file_does() {
        let dir = scratch("stream");
        for c in [Compression::Zstd, Compression::None] {
            let path = dir.join("whole.mcap");
            let bytes = numbers_log(&path, c, 3_000);
            let whole = read_log(&path).unwrap();
            assert!(!whole.truncated);
            assert_eq!(whole.messages.len(), 3_000);
            assert_eq!(whole.metadata.len(), 1);
            let cut_path = dir.join("cut.mcap");
            let step = bytes.len() / 97;
            for cut in (0..=bytes.len())
                .step_by(step)
                .chain([bytes.len() - 1, bytes.len()])
            {
                let part = &bytes[..cut];
                std::fs::write(&cut_path, part).unwrap();
                let streamed = read_log(&cut_path);
                match read_whole(part) {
                    None => assert!(
                        matches!(streamed, Err(ReadError::NotMcap { .. })),
                        "{c:?} cut at {cut}"
                    ),
                    Some(expected) => {
                        let got = streamed.unwrap();
                        assert_eq!(got.messages, expected.messages, "{c:?} cut at {cut}");
                        assert_eq!(got.metadata, expected.metadata, "{c:?} cut at {cut}");
                        assert_eq!(got.truncated, expected.truncated, "{c:?} cut at {cut}");
                        assert_eq!(got.truncated, cut < bytes.len(), "{c:?} cut at {cut}");
                    }
                }
            }
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// A record whose length field is corrupt (claiming more than the file holds, up to
    /// 2^63 bytes) ends the reading there, as a cut does: the records before it are read,
    /// the log is truncated, and nothing tries to allocate what the length claims.
    #[test]
    fn a_corrupt_record_length_reads_as_a_cut_not_as_an_allocation() {
        let dir = scratch("corrupt-length");
        let path = dir.join("whole.mcap");
        let bytes = numbers_log(&path, Compression::None, 20_000);
        // The top-level records: opcode, u64 length, body.
        let mut chunks = vec![];
        let mut at = 8;
        while at + 9 <= bytes.len() - 8 {
            let len = u64::from_le_bytes(bytes[at + 1..at + 9].try_into().unwrap()) as usize;
            if bytes[at] == 0x06 {
                chunks.push(at);
            }
            at += 9 + len;
        }
        // The last chunk: those before it hold messages (the first may hold only the
        // schema and channel, closed by the metadata record).
        assert!(chunks.len() >= 3, "{} chunks", chunks.len());
        let last = chunks[chunks.len() - 1];
        let whole = read_log(&path).unwrap();
        let all = whole.messages.len();
        let cut = dir.join("corrupt.mcap");
        for claim in [bytes.len() as u64 + 1, 1 << 40, 1 << 63] {
            let mut b = bytes.clone();
            b[last + 1..last + 9].copy_from_slice(&claim.to_le_bytes());
            std::fs::write(&cut, &b).unwrap();
            let got = read_log(&cut).unwrap();
            assert!(got.truncated, "{claim}");
            assert!(
                !got.messages.is_empty() && got.messages.len() <= all,
                "{claim}: {}",
                got.messages.len()
            );
            assert_eq!(
                got.messages[..],
                whole.messages[..got.messages.len()],
                "{claim}"
            );
            // `recover` reads the same stream: the same messages, rewritten whole.
            let out = dir.join(format!("recovered-{claim}.mcap"));
            let r = recover(&cut, &out).unwrap();
            assert!(r.input_truncated, "{claim}");
            let after = read_log(&out).unwrap();
            assert!(!after.truncated, "{claim}");
            assert_eq!(after.messages, got.messages, "{claim}");
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// Each `logging.compression` gives the chunks it names, and the same messages back.
    #[test]
    fn every_compression_reads_back_the_same_messages() {
        let dir = scratch("compression");
        let mut sizes = vec![];
        for (c, name) in [
            (Compression::Zstd, "zstd"),
            (Compression::Lz4, "lz4"),
            (Compression::None, ""),
        ] {
            let path = dir.join(format!("{c:?}.mcap"));
            let ch = vec![Channel::of::<u64>("/n", "test.N")];
            let log =
                McapLog::<Num>::create_with(&path, ch, 1 << 12, Rotation::default(), c).unwrap();
            let s = log.sender().lossless();
            for i in 0..5_000 {
                s.log(Num(i));
            }
            drop(s);
            assert_eq!(log.finish().unwrap().messages, 5_000);
            let bytes = std::fs::read(&path).unwrap();
            let summary = mcap::Summary::read(&bytes).unwrap().expect("a summary");
            assert!(!summary.chunk_indexes.is_empty());
            for chunk in &summary.chunk_indexes {
                assert_eq!(chunk.compression, name, "{c:?}");
            }
            let back = read_messages(&bytes).unwrap();
            assert_eq!(back.messages.len(), 5_000);
            assert_eq!(back.messages[4_321].2, "{\"n\":4321}");
            sizes.push(bytes.len());
        }
        // Compressed is smaller than not.
        assert!(sizes[0] < sizes[2] && sizes[1] < sizes[2], "{sizes:?}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_cut_file_is_recovered_whole_up_to_its_last_message() {
        let dir = scratch("recover");
        let path = dir.join("r.mcap");
        let bytes = numbers_log(&path, Compression::default(), 60_000);
        let cut = dir.join("cut.mcap");
        std::fs::write(&cut, &bytes[..bytes.len() * 2 / 3]).unwrap();
        let before = read_messages(&std::fs::read(&cut).unwrap()).unwrap();
        assert!(before.truncated);
        // What the mcap crate's own reader finds in the cut file, to the message.
        let whole_reader = read_whole(&std::fs::read(&cut).unwrap()).unwrap();
        assert_eq!(before.messages, whole_reader.messages);
        assert!(before.messages.len() > 30_000, "{}", before.messages.len());
        let out = dir.join("whole.mcap");
        let r = recover(&cut, &out).unwrap();
        assert!(r.input_truncated);
        assert_eq!(r.messages, before.messages.len() as u64);
        assert_eq!(r.metadata, 1);
        let after = read_messages(&std::fs::read(&out).unwrap()).unwrap();
        assert!(!after.truncated);
        assert_eq!(after.messages, before.messages);
        assert_eq!(after.metadata, before.metadata);
        // A whole file is copied whole, and says it was not cut.
        let copy = dir.join("copy.mcap");
        let r = recover(&path, &copy).unwrap();
        assert!(!r.input_truncated);
        assert_eq!((r.messages, r.metadata), (60_000, 1));
        assert_eq!(
            read_log(&copy).unwrap().messages,
            read_log(&path).unwrap().messages
        );
        // The output is new: never written over.
        let e = recover(&cut, &out).unwrap_err().to_string();
        assert!(e.contains("whole.mcap"), "{e}");
        // Stopped (a signal's flag) partway: no output, and no `.partial` left.
        let asked = std::cell::Cell::new(0);
        let stopped = dir.join("stopped.mcap");
        let e = recover_until(&cut, &stopped, &|| {
            asked.set(asked.get() + 1);
            asked.get() > 1000
        })
        .unwrap_err();
        assert!(matches!(e, ReadError::Stopped { .. }), "{e}");
        assert_eq!(
            e.to_string(),
            format!("stopped before the end: {} not written", stopped.display())
        );
        assert!(!stopped.exists() && !dir.join("stopped.mcap.partial").exists());

        // Not an MCAP: named.
        std::fs::write(dir.join("junk.mcap"), b"junk").unwrap();
        let e = recover(&dir.join("junk.mcap"), &dir.join("o.mcap"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("junk.mcap") && e.contains("not an MCAP"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn missing_parent_directories_are_created() {
        let dir = std::env::temp_dir().join(format!("mcap-dirs-{}", std::process::id()));
        let path = dir.join("a/b/run.mcap");
        let log =
            McapLog::<Num>::create(&path, vec![Channel::of::<u64>("/n", "test.N")], 4).unwrap();
        assert_eq!(log.finish().unwrap().messages, 0);
        assert!(path.exists());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn rotation_keys_are_checked_by_name() {
        let r = Rotation::from_keys(Some(1.5), Some(600.0), Some(3)).unwrap();
        assert_eq!(r.max_bytes, Some(1_500_000));
        assert_eq!(r.max_duration, Some(Duration::from_secs(600)));
        assert!(Rotation::from_keys(None, None, None).unwrap() == Rotation::default());
        for (mb, s, keep, key) in [
            (Some(0.0), None, None, "logging.max_file_mb = 0"),
            (None, Some(f64::NAN), None, "logging.max_file_s = NaN"),
            (None, Some(-1.0), None, "logging.max_file_s = -1"),
            (Some(1.0), None, Some(0), "logging.keep_last = 0"),
            (None, None, Some(2), "logging.keep_last = 2: needs"),
        ] {
            let e = Rotation::from_keys(mb, s, keep).unwrap_err();
            assert!(e.starts_with(key), "{e}");
        }
    }

    /// A log rotated every 10 ms of log time with one record at each of `times_ns`, in
    /// that order, its sender dropped.
    fn every_10_ms(path: &Path, times_ns: impl IntoIterator<Item = u64>) -> McapLog<Num> {
        let rotation = Rotation {
            max_duration: Some(Duration::from_millis(10)),
            ..Rotation::default()
        };
        let log = rotating(path, rotation);
        let s = log.sender().lossless();
        for t in times_ns {
            s.log(Num(t));
        }
        log
    }

    /// A rotating log of [`Num`] records on one channel, its `config` metadata written.
    fn rotating(path: &Path, rotation: Rotation) -> McapLog<Num> {
        let log = McapLog::<Num>::create_with(
            path,
            vec![Channel::of::<u64>("/n", "test.N")],
            1 << 12,
            rotation,
            Compression::default(),
        )
        .unwrap();
        log.metadata("config", BTreeMap::new());
        log
    }

    fn scratch(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("mcap-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    /// Every segment opens on its own, complete, with the metadata; together they hold
    /// every message once, in order.
    fn read_segments(files: &[PathBuf]) -> Vec<u64> {
        let mut times = Vec::new();
        for f in files {
            let back = read_messages(&std::fs::read(f).unwrap()).unwrap();
            assert!(!back.truncated, "{} is complete", f.display());
            assert_eq!(back.metadata[0].0, "config", "{}", f.display());
            times.extend(back.messages.iter().map(|m| m.1));
        }
        times
    }

    /// Records reach the writer out of time order (several producers): one stamped before
    /// a segment's earliest must not stretch it past the bound either (a 3 s realtime run
    /// once had a 0.5 s segment span 500.04 ms).
    #[test]
    fn a_segment_by_time_spans_less_than_the_bound_whatever_the_arrival_order() {
        let dir = scratch("rot-time-order");
        let path = dir.join("r.mcap");
        // 100 ms: 9.5 ms, then 0.6 ms earlier than the segment's first.
        let times = [100_000, 109_500, 99_400, 105_000, 120_000].map(|t_us| t_us * 1_000);
        let summary = every_10_ms(&path, times).finish().unwrap();
        assert_eq!(summary.messages, 5);
        for f in &summary.files {
            let back = read_messages(&std::fs::read(f).unwrap()).unwrap();
            let times: Vec<u64> = back.messages.iter().map(|m| m.1).collect();
            let span = times.iter().max().unwrap() - times.iter().min().unwrap();
            assert!(span < 10_000_000, "{}: {times:?}", f.display());
        }
        // 100 and 109.5 ms; 99.4 and 105 ms (99.4 would have made the first span 10.1 ms);
        // 120 ms.
        assert_eq!(summary.files.len(), 3);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_log_rotated_by_time_splits_at_the_bound_and_loses_nothing() {
        let dir = scratch("rot-time");
        let path = dir.join("r.mcap");
        // 100 ms of log time at 1 kHz: ten segments of 10 ms.
        let summary = every_10_ms(&path, (0..100).map(|i| i * 1_000_000))
            .finish()
            .unwrap();
        assert_eq!(summary.error, None);
        assert_eq!(summary.messages, 100);
        let expected: Vec<PathBuf> = (0..10).map(|n| segment_path(&path, n)).collect();
        assert_eq!(summary.files, expected);
        assert_eq!(segments_of(&path), expected);
        assert!(!path.exists(), "with rotation the base name is not a file");
        let times = read_segments(&summary.files);
        assert_eq!(times, (0..100).map(|i| i * 1_000_000).collect::<Vec<_>>());
        // Each segment spans less than the bound.
        let first = read_messages(&std::fs::read(&expected[0]).unwrap()).unwrap();
        assert_eq!(first.messages.len(), 10);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_lead_clock_is_its_log_clock_moved_on_by_the_lead_last_set() {
        let clock = LogClock::new();
        let lead = Lead::default();
        let wall = LeadClock::new(clock, lead.clone());
        let t = Instant::now() + Duration::from_millis(3);
        assert_eq!(wall.ns(t), clock.ns(t));
        lead.set(Duration::from_secs(59));
        assert_eq!(wall.ns(t), clock.ns(t) + 59_000_000_000);
        lead.set(Duration::from_micros(5));
        assert_eq!(wall.ns(t), clock.ns(t) + 5_000);
    }

    #[test]
    fn a_rotated_log_reads_back_as_one() {
        let dir = scratch("read-log");
        let path = dir.join("r.mcap");
        let log = every_10_ms(&path, (0..50).map(|i| i * 1_000_000));
        // Written at the end: only the last segment has it.
        log.metadata(
            "stop",
            BTreeMap::from([("cause".into(), "duration".into())]),
        );
        assert_eq!(log.finish().unwrap().files.len(), 5);
        let back = read_log(&path).unwrap();
        assert!(!back.truncated);
        assert_eq!(back.messages.len(), 50);
        let names: Vec<&str> = back.metadata.iter().map(|m| m.0.as_str()).collect();
        assert_eq!(names, ["config", "stop"]);
        let e = read_log(&dir.join("none.mcap")).unwrap_err().to_string();
        assert!(
            e.contains("none.mcap") && e.contains("none.000.mcap"),
            "{e}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_log_rotated_by_size_keeps_the_last_segments() {
        let dir = scratch("rot-size");
        let path = dir.join("s.mcap");
        let rotation = Rotation {
            max_bytes: Some(100_000),
            keep_last: Some(2),
            ..Rotation::default()
        };
        let log = rotating(&path, rotation);
        let s = log.sender().lossless();
        // About 1.7 MB of messages, compressed to about 0.9 MB: several segments.
        for i in 0..40_000 {
            s.log(Num(i));
        }
        drop(s);
        let summary = log.finish().unwrap();
        assert_eq!(summary.error, None);
        assert_eq!(summary.messages, 40_000);
        assert_eq!(summary.files.len(), 2, "{summary:?}");
        assert_eq!(segments_of(&path), summary.files);
        assert!(!segment_path(&path, 0).exists(), "the oldest was deleted");
        // A segment passes its bound by at most one chunk (256 KiB before compression).
        let first = std::fs::metadata(&summary.files[0]).unwrap().len();
        assert!(
            (100_000..100_000 + 256 * 1024).contains(&first),
            "{first} bytes"
        );
        let times = read_segments(&summary.files);
        // The kept segments are the run's end, without a gap.
        assert_eq!(times.last(), Some(&39_999));
        assert!(times.windows(2).all(|w| w[1] == w[0] + 1));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// A log whose writer takes a batch a minute unless woken.
    fn slow_batches(path: &Path, capacity: usize) -> McapLog<Num> {
        McapLog::<Num>::start(
            path,
            vec![Channel::of::<u64>("/n", "test.N")],
            capacity,
            Rotation::default(),
            Compression::default(),
            u64::MAX,
            Duration::from_secs(60),
        )
        .unwrap()
    }

    /// A record on the channel it names.
    struct On(usize, u64);

    impl LogRecord for On {
        fn channel(&self) -> usize {
            self.0
        }
        fn log_time_ns(&self) -> u64 {
            self.1
        }
        fn write_json(&self, out: &mut Vec<u8>) -> serde_json::Result<()> {
            serde_json::to_writer(out, &self.1)
        }
    }

    #[test]
    fn a_sender_leaves_out_the_channels_it_is_told_to() {
        let dir = scratch("leave-out");
        let path = dir.join("l.mcap");
        let channels = ["/a", "/b", "/c"].map(|t| Channel::of::<u64>(t, "test.N"));
        let log = McapLog::<On>::create(&path, channels.to_vec(), 64).unwrap();
        let all = log.sender();
        let some = log.sender().leave_out(1);
        for i in 0..3 {
            some.log(On(i, 10 + i as u64));
        }
        all.log(On(1, 20));
        drop((all, some));
        let summary = log.finish().unwrap();
        assert_eq!((summary.messages, summary.dropped), (3, 0));
        let back = read_messages(&std::fs::read(&path).unwrap()).unwrap();
        let got: Vec<(&str, u64)> = back
            .messages
            .iter()
            .map(|(t, at, _)| (t.as_str(), *at))
            .collect();
        // The other sender's record on /b is written: the filter is the sender's.
        assert_eq!(got, [("/a", 10), ("/c", 12), ("/b", 20)]);
    }

    /// A tap that keeps what it is handed.
    struct Kept(Arc<std::sync::Mutex<Vec<String>>>);

    impl Tap<On> for Kept {
        fn record(&mut self, r: &On) {
            self.0.lock().unwrap().push(format!("{} {}", r.0, r.1));
        }
        fn metadata(&mut self, name: &str, map: &BTreeMap<String, String>) {
            self.0.lock().unwrap().push(format!("{name} {map:?}"));
        }
    }

    #[test]
    fn a_tap_takes_the_records_and_metadata_in_order_and_writes_no_file() {
        let dir = scratch("tap");
        let path = dir.join("t.mcap");
        let kept = Arc::new(std::sync::Mutex::new(Vec::new()));
        let log = McapLog::<On>::tap(&path, 4, Box::new(Kept(Arc::clone(&kept)))).unwrap();
        log.metadata("config", BTreeMap::from([("k".to_owned(), "v".to_owned())]));
        let s = log.sender().lossless().leave_out(2);
        for i in 0..100 {
            s.log(On(i % 3, i as u64));
        }
        drop(s);
        let summary = log.finish().unwrap();
        let kept = kept.lock().unwrap();
        assert_eq!(kept[0], r#"config {"k": "v"}"#);
        let want: Vec<String> = (0..100)
            .filter(|i| i % 3 != 2)
            .map(|i| format!("{} {i}", i % 3))
            .collect();
        assert_eq!(kept[1..], want[..]);
        assert_eq!(
            (
                summary.messages,
                summary.dropped,
                summary.lost,
                summary.bytes
            ),
            (want.len() as u64, 0, 0, 0)
        );
        assert!(summary.files.is_empty() && !path.exists());
    }

    #[test]
    fn finish_wakes_the_writer_instead_of_waiting_for_its_batch() {
        let dir = scratch("finish-wakes");
        let log = slow_batches(&dir.join("f.mcap"), 16);
        let s = log.sender();
        for i in 0..10 {
            s.log(Num(i));
        }
        drop(s);
        let t0 = Instant::now();
        let summary = log.finish().unwrap();
        assert_eq!(summary.messages, 10);
        // Not woken, the writer would sleep out its minute.
        assert!(t0.elapsed() < Duration::from_secs(30), "{:?}", t0.elapsed());
    }

    #[test]
    fn a_lossless_sender_facing_a_full_channel_wakes_the_writer() {
        let dir = scratch("full-wakes");
        let log = slow_batches(&dir.join("f.mcap"), 4);
        let s = log.sender().lossless();
        let t0 = Instant::now();
        // 25 channels' worth: without a wake each refill would wait a minute.
        for i in 0..100 {
            s.log(Num(i));
        }
        assert!(t0.elapsed() < Duration::from_secs(30), "{:?}", t0.elapsed());
        drop(s);
        let summary = log.finish().unwrap();
        assert_eq!((summary.messages, summary.dropped), (100, 0));
    }

    #[test]
    fn a_write_error_is_seen_by_the_health_and_named_in_the_summary() {
        let dir = scratch("full");
        let path = dir.join("f.mcap");
        // A file whose writes fail past 64 kB, as on a full disk.
        let log = McapLog::<Num>::start(
            &path,
            vec![Channel::of::<u64>("/n", "test.N")],
            1 << 12,
            Rotation::default(),
            Compression::default(),
            64 * 1024,
            BATCH_INTERVAL,
        )
        .unwrap();
        let health = log.health();
        let s = log.sender().lossless();
        let end = Instant::now() + Duration::from_secs(20);
        let mut i = 0;
        while !health.failed() {
            assert!(Instant::now() < end, "the write error was never seen");
            s.log(Num(i));
            i += 1;
        }
        let error = health.error().unwrap();
        assert!(
            error.contains("f.mcap") && error.contains("No space left on device"),
            "{error}"
        );
        // The writer goes on taking records after the error (a lossless producer never
        // waits on a dead writer), counting them lost.
        for _ in 0..10_000 {
            s.log(Num(i));
        }
        drop(s);
        let summary = log.finish().unwrap();
        assert_eq!(summary.error.as_deref(), Some(error.as_str()));
        assert!(summary.lost >= 10_000, "{summary:?}");
        // What reached the file before the error reads back, and says it was cut.
        let back = read_messages(&std::fs::read(&path).unwrap()).unwrap();
        assert!(back.truncated);
        assert!(!back.messages.is_empty());
        assert!(
            back.messages
                .iter()
                .enumerate()
                .all(|(k, m)| m.1 == k as u64)
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn segments_of_ignores_other_files() {
        let dir = scratch("seg-names");
        for name in [
            "a.000.mcap",
            "a.002.mcap",
            "a.001.mcap",
            "a.mcap",
            "ab.003.mcap",
            "a.x01.mcap",
            "a.01.mcap",
        ] {
            std::fs::write(dir.join(name), b"").unwrap();
        }
        let found: Vec<String> = segments_of(&dir.join("a.mcap"))
            .iter()
            .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
            .collect();
        assert_eq!(found, ["a.000.mcap", "a.001.mcap", "a.002.mcap"]);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn full_channel_drops_and_counts() {
        let dir = std::env::temp_dir().join(format!("mcap-drop-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("d.mcap");
        let log =
            McapLog::<Num>::create(&path, vec![Channel::of::<u64>("/n", "test.N")], 1).unwrap();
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
