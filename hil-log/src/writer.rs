//! The MCAP writer thread and its senders: a bounded channel, chunks finished at least
//! once a second, segments, zstd, and the summary at `finish`.

use super::*;

/// The longest a message waits in an unfinished chunk.
pub const FLUSH_INTERVAL: Duration = Duration::from_secs(1);

/// How often the writer thread takes what the producers queued. The channel must hold
/// this long's worth of records (at 1 kHz about 60 per log; the default capacity is 65536).
pub const BATCH_INTERVAL: Duration = Duration::from_millis(10);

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

pub(super) enum Msg<R> {
    Record(R),
    Metadata(String, BTreeMap<String, String>),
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
pub(super) struct Counted {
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
pub(super) struct Segment {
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
pub(super) fn write_options(library: &str, compression: Compression) -> mcap::WriteOptions {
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
pub(super) fn open_segment(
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
pub(super) struct Writer {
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

    pub(crate) fn start(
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
pub(super) fn write_loop<R: LogRecord>(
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
pub(super) enum Dest<R> {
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
