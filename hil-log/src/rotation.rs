//! A log in segments: when it rotates, and the files of a rotated log.

use super::*;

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
