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

use std::path::{Path, PathBuf};

use hil_log::ReadBack;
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

fn messages<'a>(
    path: &'a str,
    back: &'a ReadBack,
    topic: &'a str,
) -> impl Iterator<Item = Result<(u64, Value), ExportError>> + 'a {
    back.messages
        .iter()
        .filter(move |m| m.0 == topic)
        .map(move |(t, at, json)| {
            serde_json::from_str(json)
                .map(|v| (*at, v))
                .map_err(|source| ExportError::BadMessage {
                    path: path.to_owned(),
                    topic: t.clone(),
                    source,
                })
        })
}

struct Writer {
    path: PathBuf,
    csv: csv::Writer<std::fs::File>,
    columns: Vec<String>,
    rows: usize,
}

impl Writer {
    fn create(dir: &Path, name: &str, columns: Vec<String>) -> Result<Self, ExportError> {
        let path = dir.join(name);
        let err = |source| ExportError::Write {
            path: path.clone(),
            source,
        };
        let mut csv = csv::Writer::from_path(&path).map_err(err)?;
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

fn pick(v: &Value, base: &str, cols: Columns) -> impl Iterator<Item = String> {
    cols.iter()
        .map(move |(_, p)| field(v.pointer(&format!("{base}{p}"))))
        .collect::<Vec<_>>()
        .into_iter()
}

/// Writes the CSV files of a run into `dir` (created if missing): the daemon's log
/// `run`, and the emulator's `emulator` for the plant's files (they are left out without
/// it). Each log is read with [`hil_log::read_log`]: a file, or a rotated log's segments.
pub fn export(run: &Path, emulator: Option<&Path>, dir: &Path) -> Result<Export, ExportError> {
    let run_name = run.display().to_string();
    let back = hil_log::read_log(run)?;
    let emu = emulator.map(hil_log::read_log).transpose()?;
    let emu_name = emulator
        .map(|p| p.display().to_string())
        .unwrap_or_default();
    if !back.messages.iter().any(|m| m.0 == "/control/cycle") {
        return Err(ExportError::NoCycles(run_name));
    }
    std::fs::create_dir_all(dir).map_err(|e| ExportError::Write {
        path: dir.to_owned(),
        source: e.into(),
    })?;
    let mut tables = Vec::new();

    // Cycles, with their timing (the same cycle number; logged right after the cycle).
    let mut timing = std::collections::HashMap::new();
    for m in messages(&run_name, &back, "/loop/timing") {
        let (_, v) = m?;
        if let Some(c) = v["cycle"].as_u64() {
            timing.insert(c, v);
        }
    }
    let mut w = Writer::create(dir, "cycles.csv", names(&["log_time_ns"], &[CYCLE, TIMING]))?;
    for m in messages(&run_name, &back, "/control/cycle") {
        let (at, v) = m?;
        let t = v["cycle"].as_u64().and_then(|c| timing.get(&c));
        let mut row = vec![at.to_string()];
        row.extend(pick(&v, "", CYCLE));
        row.extend(
            TIMING
                .iter()
                .map(|(_, p)| field(t.and_then(|t| t.pointer(p)))),
        );
        w.row(row)?;
    }
    tables.push(w.finish()?);

    if let Some(emu) = &emu {
        let mut w = Writer::create(dir, "plant.csv", names(&["log_time_ns"], &[TRUTH, SYNC]))?;
        for m in messages(&emu_name, emu, "/plant/sync") {
            let (at, v) = m?;
            let mut row = vec![at.to_string()];
            row.extend(pick(&v, "/truth", TRUTH));
            row.extend(pick(&v, "", SYNC));
            w.row(row)?;
        }
        tables.push(w.finish()?);
        let mut w = Writer::create(
            dir,
            "plant_events.csv",
            names(&["log_time_ns", "kind", "kind_code"], &[TRUTH]),
        )?;
        for m in messages(&emu_name, emu, "/plant/event") {
            let (at, v) = m?;
            let mut row = vec![
                at.to_string(),
                field(v.get("kind")),
                field(v.get("kind_code")),
            ];
            row.extend(pick(&v, "/truth", TRUTH));
            w.row(row)?;
        }
        tables.push(w.finish()?);
    }

    let mut w = Writer::create(
        dir,
        "events.csv",
        vec![
            "log_time_ns".into(),
            "source".into(),
            "kind".into(),
            "json".into(),
        ],
    )?;
    let mut events: Vec<(u64, &str, Value)> = Vec::new();
    for m in messages(&run_name, &back, "/drive/state") {
        let (at, v) = m?;
        events.push((at, "daemon", v));
    }
    if let Some(emu) = &emu {
        for m in messages(&emu_name, emu, "/drive/event") {
            let (at, v) = m?;
            events.push((at, "emulator", v));
        }
    }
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
    Ok(Export {
        tables,
        truncated: back.truncated || emu.is_some_and(|e| e.truncated),
    })
}
