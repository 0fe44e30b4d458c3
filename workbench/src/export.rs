//! `hil-daemon export`: a run's MCAP records as CSV files for MATLAB, Python or a
//! spreadsheet: one header line, SI units in the column names, one row per record.
//!
//! - `cycles.csv`: `/control/cycle`, with the loop's timing of the same cycle;
//! - `plant.csv`: `/plant/sync`, the plant truth at each SYNC (from the emulator's MCAP);
//! - `plant_events.csv`: `/plant/event` (stick, breakaway, impact, ...);
//! - `events.csv`: `/drive/state` (daemon) and `/drive/event` (emulator): state changes,
//!   EMCYs, bus errors, transitions, faults, the event itself as JSON.
//!
//! Booleans are written 0/1 and a missing value as an empty field, which MATLAB's
//! `readtable` reads as NaN.
//!
//! Each file is written under a temporary name (`NAME.partial`) and takes its own only when
//! the whole export has succeeded: an export that fails (a bad message, the emulator log of
//! another run) leaves the directory's files as they were.

use std::path::{Path, PathBuf};

use serde::Serialize;
use serde_json::Value;

/// Why a run could not be exported.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    /// A log could not be read.
    #[error(transparent)]
    Read(#[from] hil_log::ReadError),
    /// The daemon's log has no cycles: not a run log.
    #[error("{0}: no /control/cycle messages: is this a hil-daemon run log?")]
    NoCycles(String),
    /// A message is not the JSON its topic has.
    #[error("{path}: a {topic} message is not JSON: {source}")]
    BadMessage {
        /// The log.
        path: String,
        /// Its topic.
        topic: String,
        /// Why.
        #[source]
        source: serde_json::Error,
    },
    /// The emulator's log is not the run's.
    #[error(transparent)]
    NotTheRun(#[from] crate::analyze::NotTheRun),
    /// SIGINT or SIGTERM ([`hil_daemon::run::watch_signals`]) stopped the export: nothing was
    /// written.
    #[error("stopped by {}: nothing written, the directory's files are as they were", .0.name())]
    Interrupted(hil_daemon::cycle::StopCause),
    /// Writing a CSV file failed.
    #[error("cannot write {}: {source}", path.display())]
    Write {
        /// The file.
        path: PathBuf,
        /// Why.
        #[source]
        source: csv::Error,
    },
}

/// One CSV file written.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Table {
    /// The file.
    pub path: PathBuf,
    /// Data rows (the header not counted).
    pub rows: usize,
    /// The header.
    pub columns: Vec<String>,
}

/// What `export` wrote.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Export {
    /// The files, in the order above.
    pub tables: Vec<Table>,
    /// A log ended early (a crash): exported up to where it ends.
    pub truncated: bool,
}

/// (column, JSON pointer into the message).
type Columns = &'static [(&'static str, &'static str)];

const CYCLE: Columns = &[
    ("cycle", "/cycle"),
    ("t_s", "/t_s"),
    ("reference_rad", "/control/reference_rad"),
    ("q_m_rad", "/q_m"),
    ("qdot_m_rad_per_s", "/qdot_m"),
    ("error_rad", "/control/error_rad"),
    ("integral_rad_s", "/control/integral_rad_s"),
    ("command_unsat_nm", "/control/command_unsat_nm"),
    ("command_nm", "/control/command_nm"),
    ("saturated", "/control/saturated"),
    ("torque_cmd_permille", "/torque_cmd_permille"),
    ("torque_actual_permille", "/torque_actual_permille"),
    ("statusword", "/statusword"),
    ("state", "/state"),
    ("state_code", "/state_code"),
    ("feedback_ok", "/feedback_ok"),
];

const TIMING: Columns = &[
    ("wake_latency_us", "/wake_latency_us"),
    ("sync_to_feedback_us", "/sync_to_feedback_us"),
    ("compute_us", "/compute_us"),
    ("missed_feedback", "/missed_feedback"),
    ("overruns", "/overruns"),
    ("late_syncs", "/late_syncs"),
];

const TRUTH: Columns = &[
    ("t_s", "/t_s"),
    ("q_m_rad", "/q_m"),
    ("qdot_m_rad_per_s", "/qdot_m"),
    ("q_l_rad", "/q_l"),
    ("qdot_l_rad_per_s", "/qdot_l"),
    ("gap_rad", "/gap_rad"),
    ("mode", "/mode"),
    ("mode_code", "/mode_code"),
    ("side", "/side"),
    ("side_code", "/side_code"),
    ("stuck", "/stuck"),
    ("torque_nm", "/torque_nm"),
    ("friction_nm", "/friction_nm"),
    ("regime", "/regime"),
    ("regime_code", "/regime_code"),
    ("partition", "/partition"),
    ("partition_code", "/partition_code"),
];

const SYNC: Columns = &[
    ("sync", "/sync"),
    ("state", "/state"),
    ("state_code", "/state_code"),
    ("statusword", "/statusword"),
    ("position_counts", "/position_counts"),
    ("velocity_units", "/velocity_units"),
    ("torque_permille", "/torque_permille"),
];

/// A field as CSV text: numbers and strings as they are, booleans 0/1, absent or null
/// empty.
fn field(v: Option<&Value>) -> String {
    match v {
        None | Some(Value::Null) => String::new(),
        Some(Value::Bool(b)) => u8::from(*b).to_string(),
        Some(Value::String(s)) => s.clone(),
        Some(Value::Number(n)) => n.to_string(),
        Some(other) => other.to_string(),
    }
}

/// A message's JSON, or the error naming its log and topic.
fn parse(path: &str, topic: &str, data: &[u8]) -> Result<Value, ExportError> {
    serde_json::from_slice(data).map_err(|source| ExportError::BadMessage {
        path: path.to_owned(),
        topic: topic.to_owned(),
        source,
    })
}

/// [`hil_log::visit_log`] with a handler that can fail: the first error is the export's,
/// and the messages after it are not handled. A SIGINT or SIGTERM is such an error.
fn visit(
    path: &Path,
    mut each: impl FnMut(&str, u64, &[u8]) -> Result<(), ExportError>,
) -> Result<hil_log::Visited, ExportError> {
    let mut failed = None;
    let read = hil_log::visit_log(path, &mut |topic, at, data| {
        if failed.is_none() {
            failed = match hil_daemon::run::signalled() {
                Some(cause) => Some(ExportError::Interrupted(cause)),
                None => each(topic, at, data).err(),
            };
        }
    })?;
    failed.map_or(Ok(read), Err)
}

/// Cycles waiting for their `/loop/timing` (logged right after each cycle) before they
/// are written: a cycle whose timing has not come while this many cycles wait behind it
/// is written without it; as many timings that came before their cycle are kept.
const TIMING_WINDOW: usize = 64;

/// `cycles.csv`, written as the daemon's log is read: each `/control/cycle` joined with
/// the `/loop/timing` of the same cycle number, so that a long log's messages are not
/// held. The file (and the directory) are made at the first cycle.
struct Cycles<'a> {
    dir: &'a Path,
    staged: &'a Staged,
    w: Option<Writer>,
    /// (log time, cycle number, the cycle, its timing), in log order.
    pending: std::collections::VecDeque<(u64, Option<u64>, Value, Option<Value>)>,
    /// Timings that came before their cycle.
    early: std::collections::VecDeque<(u64, Value)>,
}

impl<'a> Cycles<'a> {
    fn new(dir: &'a Path, staged: &'a Staged) -> Self {
        Self {
            dir,
            staged,
            w: None,
            pending: std::collections::VecDeque::new(),
            early: std::collections::VecDeque::new(),
        }
    }

    fn cycle(&mut self, at: u64, v: Value) -> Result<(), ExportError> {
        if self.w.is_none() {
            self.staged.make_dir(self.dir)?;
            let columns = names(&["log_time_ns"], &[CYCLE, TIMING]);
            self.w = Some(Writer::create(
                self.staged,
                self.dir,
                "cycles.csv",
                columns,
            )?);
        }
        let n = v["cycle"].as_u64();
        let timing = n
            .and_then(|n| self.early.iter().position(|(c, _)| *c == n))
            .and_then(|i| self.early.remove(i))
            .map(|(_, t)| t);
        self.pending.push_back((at, n, v, timing));
        self.flush(TIMING_WINDOW)
    }

    fn timing(&mut self, v: Value) -> Result<(), ExportError> {
        let Some(n) = v["cycle"].as_u64() else {
            return Ok(());
        };
        match self
            .pending
            .iter_mut()
            .rev()
            .find(|p| p.1 == Some(n) && p.3.is_none())
        {
            Some(p) => p.3 = Some(v),
            None => {
                self.early.push_back((n, v));
                if self.early.len() > TIMING_WINDOW {
                    self.early.pop_front();
                }
            }
        }
        self.flush(TIMING_WINDOW)
    }

    /// Writes the cycles at the front that have their timing, and any beyond `keep`.
    fn flush(&mut self, keep: usize) -> Result<(), ExportError> {
        let Some(w) = self.w.as_mut() else {
            return Ok(());
        };
        while let Some(front) = self.pending.front() {
            if front.3.is_none() && self.pending.len() <= keep {
                break;
            }
            let Some((at, _, v, t)) = self.pending.pop_front() else {
                break;
            };
            let mut row = vec![at.to_string()];
            row.extend(pick(&v, "", CYCLE));
            row.extend(
                TIMING
                    .iter()
                    .map(|(_, p)| field(t.as_ref().and_then(|t| at_path(t, p)))),
            );
            w.row(row)?;
        }
        Ok(())
    }

    /// The table, or `None` if the log had no cycles.
    fn finish(mut self) -> Result<Option<Table>, ExportError> {
        self.flush(0)?;
        self.w.map(Writer::finish).transpose()
    }
}

/// The export's files under their temporary names, and the directory if the export made it:
/// [`Staged::commit`] gives each file its own name; dropped uncommitted (the export failed),
/// it removes them, and the directory if it made it.
#[derive(Default)]
struct Staged {
    /// (temporary, final) names.
    files: std::cell::RefCell<Vec<(PathBuf, PathBuf)>>,
    made_dir: std::cell::RefCell<Option<PathBuf>>,
}

impl Staged {
    /// Makes `dir` (and its parents) if missing.
    fn make_dir(&self, dir: &Path) -> Result<(), ExportError> {
        if !dir.is_dir() {
            std::fs::create_dir_all(dir).map_err(|e| ExportError::Write {
                path: dir.to_owned(),
                source: e.into(),
            })?;
            *self.made_dir.borrow_mut() = Some(dir.to_owned());
        }
        Ok(())
    }

    /// A file `name` of `dir`, to be written under its temporary name
    /// ([`hil_log::partial_path`]), which it returns.
    fn file(&self, dir: &Path, name: &str) -> PathBuf {
        let path = dir.join(name);
        let tmp = hil_log::partial_path(&path);
        self.files.borrow_mut().push((tmp.clone(), path));
        tmp
    }

    /// Every file takes its own name.
    fn commit(self) -> Result<(), ExportError> {
        let files = std::mem::take(&mut *self.files.borrow_mut());
        self.made_dir.borrow_mut().take();
        for (tmp, path) in files {
            std::fs::rename(&tmp, &path).map_err(|e| ExportError::Write {
                path: path.clone(),
                source: e.into(),
            })?;
        }
        Ok(())
    }
}

impl Drop for Staged {
    fn drop(&mut self) {
        for (tmp, _) in self.files.get_mut().drain(..) {
            let _ = std::fs::remove_file(tmp);
        }
        if let Some(dir) = self.made_dir.get_mut().take() {
            // Only if empty: nothing but the export's own files was ever in it.
            let _ = std::fs::remove_dir(dir);
        }
    }
}

struct Writer {
    path: PathBuf,
    csv: csv::Writer<std::fs::File>,
    columns: Vec<String>,
    rows: usize,
}

impl Writer {
    /// `dir/name`, written under its temporary name until the export commits.
    fn create(
        staged: &Staged,
        dir: &Path,
        name: &str,
        columns: Vec<String>,
    ) -> Result<Self, ExportError> {
        let path = dir.join(name);
        let err = |source| ExportError::Write {
            path: path.clone(),
            source,
        };
        let mut csv = csv::Writer::from_path(staged.file(dir, name)).map_err(err)?;
        csv.write_record(&columns).map_err(err)?;
        Ok(Self {
            path,
            csv,
            columns,
            rows: 0,
        })
    }

    fn row(&mut self, fields: Vec<String>) -> Result<(), ExportError> {
        self.csv
            .write_record(&fields)
            .map_err(|source| ExportError::Write {
                path: self.path.clone(),
                source,
            })?;
        self.rows += 1;
        Ok(())
    }

    fn finish(mut self) -> Result<Table, ExportError> {
        self.csv.flush().map_err(|e| ExportError::Write {
            path: self.path.clone(),
            source: e.into(),
        })?;
        Ok(Table {
            path: self.path,
            rows: self.rows,
            columns: self.columns,
        })
    }
}

fn names(prefix: &[&str], cols: &[Columns]) -> Vec<String> {
    prefix
        .iter()
        .map(|s| (*s).to_owned())
        .chain(
            cols.iter()
                .flat_map(|c| c.iter().map(|(n, _)| (*n).to_owned())),
        )
        .collect()
}

/// The value at `path` (`/a/b`; "" is `v` itself) of `v`: a JSON pointer whose tokens
/// are plain keys, as the columns' are, looked up without `Value::pointer`'s allocations
/// for its escapes (most of an export's time went into them).
fn at_path<'v>(v: &'v Value, path: &str) -> Option<&'v Value> {
    path.split('/').skip(1).try_fold(v, |v, key| v.get(key))
}

/// The fields of `cols` under the object at `base` of `v` ("" for `v` itself).
fn pick(v: &Value, base: &str, cols: Columns) -> impl Iterator<Item = String> {
    let under = at_path(v, base);
    cols.iter()
        .map(move |(_, p)| field(under.and_then(|u| at_path(u, p))))
}

/// Writes the CSV files of a run into `dir` (created if missing): the daemon's log
/// `run`, and the emulator's `emulator` for the plant's files (they are left out without
/// it). Each log is read with [`hil_log::visit_log`] (a file, or a rotated log's
/// segments) and written as it is read: what is held is the drive's events, not the log.
/// A daemon log without cycles is an error, and nothing is written; so is an emulator log
/// that is not the run's (no `/plant/sync` record within 2 s of the run's cycles), and any
/// other error: the files take their names only when the whole export has succeeded.
pub fn export(run: &Path, emulator: Option<&Path>, dir: &Path) -> Result<Export, ExportError> {
    let run_name = run.display().to_string();
    // A missing log is an error before anything is written.
    hil_log::log_files(run)?;
    if let Some(e) = emulator {
        hil_log::log_files(e)?;
    }
    let staged = Staged::default();
    let mut tables = Vec::new();
    let mut events: Vec<(u64, &str, Value)> = Vec::new();

    // Cycles, with their timing (the same cycle number; logged right after the cycle).
    let mut cycles = Cycles::new(dir, &staged);
    let mut span: Option<(u64, u64)> = None;
    let run_read = visit(run, |topic, at, data| match topic {
        "/control/cycle" => parse(&run_name, topic, data).and_then(|v| {
            span = Some((span.map_or(at, |s| s.0), at));
            cycles.cycle(at, v)
        }),
        "/loop/timing" => parse(&run_name, topic, data).and_then(|v| cycles.timing(v)),
        "/drive/state" => parse(&run_name, topic, data).map(|v| events.push((at, "daemon", v))),
        _ => Ok(()),
    })?;
    tables.push(
        cycles
            .finish()?
            .ok_or_else(|| ExportError::NoCycles(run_name.clone()))?,
    );

    let mut emu_truncated = false;
    if let Some(emulator) = emulator {
        let emu_name = emulator.display().to_string();
        let mut same = crate::analyze::SameRun::new(span);
        let mut sync = Writer::create(
            &staged,
            dir,
            "plant.csv",
            names(&["log_time_ns"], &[TRUTH, SYNC]),
        )?;
        let mut plant_events = Writer::create(
            &staged,
            dir,
            "plant_events.csv",
            names(&["log_time_ns", "kind", "kind_code"], &[TRUTH]),
        )?;
        let read = visit(emulator, |topic, at, data| match topic {
            "/plant/sync" => parse(&emu_name, topic, data).and_then(|v| {
                same.sync(at);
                let mut row = vec![at.to_string()];
                row.extend(pick(&v, "/truth", TRUTH));
                row.extend(pick(&v, "", SYNC));
                sync.row(row)
            }),
            "/plant/event" => parse(&emu_name, topic, data).and_then(|v| {
                let mut row = vec![
                    at.to_string(),
                    field(v.get("kind")),
                    field(v.get("kind_code")),
                ];
                row.extend(pick(&v, "/truth", TRUTH));
                plant_events.row(row)
            }),
            "/drive/event" => {
                parse(&emu_name, topic, data).map(|v| events.push((at, "emulator", v)))
            }
            _ => Ok(()),
        })?;
        same.check(
            (&run_name, crate::analyze::run_id(&run_read.metadata)),
            (&emu_name, crate::analyze::run_id(&read.metadata)),
        )?;
        tables.push(sync.finish()?);
        tables.push(plant_events.finish()?);
        emu_truncated = read.truncated;
    }

    let mut w = Writer::create(
        &staged,
        dir,
        "events.csv",
        vec![
            "log_time_ns".into(),
            "source".into(),
            "kind".into(),
            "json".into(),
        ],
    )?;
    events.sort_by_key(|e| e.0);
    for (at, source, v) in events {
        // Externally tagged enums: {"Kind": {...}} or "Kind".
        let kind = match &v {
            Value::Object(o) => o.keys().next().cloned().unwrap_or_default(),
            Value::String(s) => s.clone(),
            _ => String::new(),
        };
        w.row(vec![at.to_string(), source.into(), kind, v.to_string()])?;
    }
    tables.push(w.finish()?);
    staged.commit()?;
    Ok(Export {
        tables,
        truncated: run_read.truncated || emu_truncated,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("hil-export-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    /// Each cycle gets the timing of its own number, logged after it or before it; one
    /// whose timing never comes is written without it, in its place.
    #[test]
    fn cycles_are_joined_with_their_own_timing() {
        let dir = scratch("join");
        let staged = Staged::default();
        let mut c = Cycles::new(&dir, &staged);
        let cycle = |n: u64| serde_json::json!({ "cycle": n, "t_s": n as f64 * 1e-3 });
        let timing = |n: u64| serde_json::json!({ "cycle": n, "compute_us": n * 10 });
        c.cycle(1, cycle(1)).unwrap();
        c.timing(timing(1)).unwrap();
        c.timing(timing(2)).unwrap(); // before its cycle
        c.cycle(2, cycle(2)).unwrap();
        c.cycle(3, cycle(3)).unwrap(); // its timing never comes
        for n in 4..200 {
            c.cycle(n, cycle(n)).unwrap();
            c.timing(timing(n)).unwrap();
        }
        let t = c.finish().unwrap().unwrap();
        staged.commit().unwrap();
        assert_eq!(t.rows, 199);
        let mut r = csv::Reader::from_path(dir.join("cycles.csv")).unwrap();
        let col = |name: &str| t.columns.iter().position(|c| c == name).unwrap();
        let (cy, cu) = (col("cycle"), col("compute_us"));
        let rows: Vec<(String, String)> = r
            .records()
            .map(|x| {
                let x = x.unwrap();
                (x[cy].to_owned(), x[cu].to_owned())
            })
            .collect();
        assert_eq!(rows[0], ("1".into(), "10".into()));
        assert_eq!(rows[1], ("2".into(), "20".into()));
        assert_eq!(rows[2], ("3".into(), String::new()));
        assert_eq!(rows[198], ("199".into(), "1990".into()));
        let numbers: Vec<u64> = rows.iter().map(|r| r.0.parse().unwrap()).collect();
        assert_eq!(numbers, (1..200).collect::<Vec<_>>());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_path_is_a_json_pointer_of_plain_keys() {
        let v = serde_json::json!({ "a": { "b": 1 }, "c": [2] });
        assert_eq!(at_path(&v, ""), Some(&v));
        assert_eq!(at_path(&v, "/a/b"), v.pointer("/a/b"));
        assert_eq!(at_path(&v, "/a/x"), None);
        assert_eq!(at_path(&v, "/a/b/c"), None);
    }

    /// The emulator log of another run (an hour later), or a log without SYNC records (the
    /// daemon's own, given twice), is an error naming the files, and the directory's files
    /// are as they were: an earlier export's stay, no `.partial` is left, and a directory
    /// the export made is gone. The same run's log, its safe stop's SYNCs a second after
    /// the last cycle, is exported.
    #[test]
    fn an_emulator_log_of_another_run_is_refused_and_nothing_replaced() {
        use crate::analyze::tests::{at_rest_on_target, emulator_mcap_from};
        let dir = scratch("other-run");
        std::fs::create_dir_all(&dir).unwrap();
        let file = |name: &str, bytes: &[u8]| {
            let p = dir.join(name);
            std::fs::write(&p, bytes).unwrap();
            p
        };
        let run = file("run.mcap", &at_rest_on_target(1000, 0.001, "export-run"));
        let rows: Vec<(f64, &'static str)> =
            (0..1000).map(|k| (k as f64 * 0.001, "BM-high")).collect();
        let hour = 3_600_000_000_000;
        let later = file(
            "later.mcap",
            &emulator_mcap_from(&rows, "export-later", hour),
        );
        let stop = file(
            "stop.mcap",
            &emulator_mcap_from(&rows, "export-stop", 1_999_000_000),
        );
        let out = dir.join("csv");
        std::fs::create_dir_all(&out).unwrap();
        std::fs::write(out.join("cycles.csv"), "an earlier export\n").unwrap();
        let listing = |d: &Path| {
            let mut names: Vec<String> = std::fs::read_dir(d)
                .unwrap()
                .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
                .collect();
            names.sort();
            names
        };
        for (emulator, says) in [(&later, "another run's log"), (&run, "no /plant/sync")] {
            let e = export(&run, Some(emulator), &out).unwrap_err();
            let text = e.to_string();
            assert!(
                matches!(e, ExportError::NotTheRun(_))
                    && text.starts_with(&emulator.display().to_string())
                    && text.contains(says),
                "{text}"
            );
            assert_eq!(listing(&out), ["cycles.csv"]);
            assert_eq!(
                std::fs::read_to_string(out.join("cycles.csv")).unwrap(),
                "an earlier export\n"
            );
            let fresh = dir.join("fresh");
            export(&run, Some(emulator), &fresh).unwrap_err();
            assert!(!fresh.exists());
        }
        let done = export(&run, Some(&stop), &out).unwrap();
        assert_eq!(done.tables[0].rows, 1000);
        assert_eq!(done.tables[1].rows, 1000);
        assert_eq!(
            listing(&out),
            ["cycles.csv", "events.csv", "plant.csv", "plant_events.csv"]
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// No cycle, no file and no directory.
    #[test]
    fn no_cycles_write_nothing() {
        let dir = scratch("none");
        let staged = Staged::default();
        let mut c = Cycles::new(&dir, &staged);
        c.timing(serde_json::json!({ "cycle": 1 })).unwrap();
        assert!(c.finish().unwrap().is_none());
        assert!(!dir.exists());
    }
}
