//! A cut log rewritten whole, read as the same stream.

use super::*;

/// What [`recover()`] wrote.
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

/// [`recover()`], which stops when `stop` says so (it is asked before each record: a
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
pub(super) fn recover_into(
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
