//! Reading a log back: one file (cut files included), or a run's segments, whole or
//! streamed message by message.

use super::*;

/// Reads every message of an MCAP file: (topic, log time, JSON). A file cut short (a
/// crash) is read up to its last complete record, and `truncated` says so.
pub fn read_messages(bytes: &[u8]) -> Result<ReadBack, mcap::McapError> {
    read_back(|each| visit_messages(bytes, each))
}

/// Every message a visit hands over, kept as a [`ReadBack`].
pub(super) fn read_back<E>(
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
pub(super) enum StreamError {
    /// The input could not be read.
    Io(std::io::Error),
    /// It is not an MCAP: it does not begin with the magic.
    Mcap(mcap::McapError),
    /// What the records were handed to failed (a recovered log's writer).
    Sink(mcap::McapError),
}

/// What [`stream_messages`] found besides the messages.
pub(super) struct Streamed {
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
pub(super) fn stream_messages(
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
pub(super) enum Item<'a> {
    /// A message, with its channel (and the channel's schema).
    Message(mcap::Message<'a>),
    /// A metadata record.
    Metadata(mcap::records::Metadata),
}

/// Reads the MCAP magic that begins `input`: anything else, a shorter input included, is
/// not an MCAP.
pub(super) fn expect_magic(input: &mut dyn std::io::Read) -> Result<(), StreamError> {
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
pub(super) fn stream_records(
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
pub(super) fn ends_with_magic(file: &mut File, len: u64) -> std::io::Result<bool> {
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
