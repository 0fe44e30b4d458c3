//! `hil-daemon sweep`: a grid of configs run in lockstep, in parallel, each classified by
//! `analyze` (settled, stick-slip, chatter, saturated, diverged), written as CSV and JSON
//! with the design report's spectral radius per partition, and drawn as a map of two keys
//! with the linear analysis' rho = 1 boundary on it.
//!
//! A point of the grid is the config file with some keys replaced (`--set KEY=LIST`, any
//! dotted key of the config). Gains given as `controller.gains.*` start from the gains the
//! config designs, so `--set controller.gains.kp=...` sweeps around them.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use rayon::prelude::*;
use serde::Serialize;

use crate::analyze::{self, Class, Options as AnalyzeOptions};
use hil_daemon::config::{Config, Pace};
use hil_daemon::cycle::StopCause;
use hil_daemon::design;
use hil_daemon::run::{self, Overrides, gains_of};

mod map;

/// One swept key and its values.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Axis {
    /// Dotted config key (`controller.gains.kp`, `cycle.period_us`, `plant.backlash_rad`).
    pub key: String,
    /// Its values, in order.
    pub values: Vec<toml::Value>,
}

/// Why a sweep could not run; each names what was wrong.
#[derive(Debug, thiserror::Error)]
pub enum SweepError {
    /// A `--set` argument that is not `KEY=LIST`.
    #[error("--set {arg:?}: {reason}")]
    BadSet {
        /// The argument.
        arg: String,
        /// What is wrong with it.
        reason: String,
    },
    /// The base config.
    #[error(transparent)]
    Config(#[from] hil_daemon::config::ConfigError),
    /// A grid point whose config does not parse or validate.
    #[error("grid point {point}: {message}")]
    Point {
        /// `key=value, ...`.
        point: String,
        /// The config error.
        message: String,
    },
    /// The config's own gains could not be designed.
    #[error("design: {0}")]
    Design(String),
    /// Writing the outputs.
    #[error("{path}: {message}")]
    Write {
        /// The file.
        path: PathBuf,
        /// What failed.
        message: String,
    },
}

/// How to sweep.
#[derive(Clone, Debug)]
pub struct Options {
    /// Runs at once (default: the cores).
    pub jobs: usize,
    /// Where `sweep.csv`, `sweep.json`, `sweep.png` and the runs' MCAPs go.
    pub out: PathBuf,
    /// Simulated length of each run (default: the config's).
    pub duration_s: Option<f64>,
    /// Keep each run's MCAPs in `OUT/runs/` (default: deleted once analysed).
    pub keep_runs: bool,
    /// Settling band as a fraction of the step.
    pub band_fraction: f64,
    /// Draw a progress bar on the terminal.
    pub progress: bool,
}

/// `KEY=LIST`: LIST is comma-separated values (numbers, `true`/`false`, strings) or
/// `START:STOP:COUNT`, COUNT values evenly spaced from START to STOP.
pub fn parse_set(arg: &str) -> Result<Axis, SweepError> {
    let bad = |reason: &str| SweepError::BadSet {
        arg: arg.to_owned(),
        reason: reason.to_owned(),
    };
    let (key, list) = arg
        .split_once('=')
        .ok_or_else(|| bad("expected KEY=LIST, e.g. controller.gains.kp=10,15,20"))?;
    let key = key.trim();
    if key.is_empty() || key.split('.').any(|p| p.trim().is_empty()) {
        return Err(bad("the key is empty or has an empty part"));
    }
    let list = list.trim();
    let parts: Vec<&str> = list.split(':').collect();
    let values = if parts.len() == 3 {
        let num = |s: &str, what: &str| {
            s.trim()
                .parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| bad(&format!("{what} {s:?} of START:STOP:COUNT is not a number")))
        };
        let (a, b) = (num(parts[0], "START")?, num(parts[1], "STOP")?);
        let n: usize = parts[2]
            .trim()
            .parse()
            .ok()
            .filter(|n| *n >= 2)
            .ok_or_else(|| bad("COUNT of START:STOP:COUNT must be an integer >= 2"))?;
        (0..n)
            .map(|i| toml::Value::Float(a + (b - a) * i as f64 / (n - 1) as f64))
            .collect()
    } else {
        list.split(',')
            .map(|v| {
                let v = v.trim();
                if v.is_empty() {
                    return Err(bad("an empty value in the list"));
                }
                Ok(parse_value(v))
            })
            .collect::<Result<Vec<_>, _>>()?
    };
    Ok(Axis {
        key: key.to_owned(),
        values,
    })
}

/// A TOML value as written (`12.5`, `1000`, `true`, `"CM-low"`), else the text as a string.
fn parse_value(v: &str) -> toml::Value {
    format!("v = {v}")
        .parse::<toml::Table>()
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(v.to_owned()))
}

/// Sets dotted `key` in `table`, creating the tables on the way.
fn set_key(table: &mut toml::Table, key: &str, value: toml::Value) -> Result<(), String> {
    let mut parts: Vec<&str> = key.split('.').collect();
    let last = parts.pop().unwrap_or_default();
    let mut t = table;
    for (i, p) in parts.iter().enumerate() {
        let entry = t
            .entry(p.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        t = entry
            .as_table_mut()
            .ok_or_else(|| format!("{key}: {} is a value, not a table", parts[..=i].join(".")))?;
    }
    t.insert(last.to_owned(), value);
    Ok(())
}

/// One point: (key, value) per axis.
pub type Point = Vec<(String, toml::Value)>;

/// The grid, the first axis varying slowest.
pub fn grid(axes: &[Axis]) -> Vec<Point> {
    let mut points: Vec<Point> = vec![Vec::new()];
    for a in axes {
        points = points
            .into_iter()
            .flat_map(|p| {
                a.values.iter().map(move |v| {
                    let mut q = p.clone();
                    q.push((a.key.clone(), v.clone()));
                    q
                })
            })
            .collect();
    }
    points
}

fn describe(point: &Point) -> String {
    point
        .iter()
        .map(|(k, v)| format!("{k}={v}"))
        .collect::<Vec<_>>()
        .join(", ")
}

/// The base config as a TOML table, with the designed gains made explicit when gains are
/// swept.
fn base_table(path: &Path, axes: &[Axis]) -> Result<(toml::Table, Config), SweepError> {
    let text = std::fs::read_to_string(path).map_err(|source| {
        SweepError::Config(hil_daemon::config::ConfigError::Read {
            path: path.to_owned(),
            source,
        })
    })?;
    let cfg = Config::from_text(path, &text)?;
    let mut table: toml::Table = text
        .parse()
        .map_err(|e: toml::de::Error| SweepError::Point {
            point: "(the config itself)".into(),
            message: e.to_string(),
        })?;
    if axes.iter().any(|a| a.key.starts_with("controller.gains.")) && cfg.controller.gains.is_none()
    {
        let g = gains_of(&cfg).map_err(|e| SweepError::Design(e.to_string()))?;
        // The designed gains replace the design (a config gives one or the other).
        if let Some(c) = table
            .get_mut("controller")
            .and_then(toml::Value::as_table_mut)
        {
            for k in ["design", "discrete", "q", "r"] {
                c.remove(k);
            }
        }
        for (k, v) in [("kp", g.kp), ("kv", g.kv), ("ki", g.ki), ("ku", g.ku)] {
            set_key(
                &mut table,
                &format!("controller.gains.{k}"),
                toml::Value::Float(v),
            )
            .map_err(SweepError::Design)?;
        }
    }
    Ok((table, cfg))
}

/// The axes with the values of a key the config holds as an integer (`cycle.period_us`,
/// ...) made integers, so that a range such as `200:1600:8` sets them; a value with a
/// fraction there is an error naming the key and the value.
fn integers_where_the_config_has_them(
    cfg: &Config,
    axes: &[Axis],
) -> Result<Vec<Axis>, SweepError> {
    // A config the TOML serializer cannot write leaves every axis as it is.
    let schema = toml::Table::try_from(cfg).unwrap_or_default();
    axes.iter()
        .map(|a| {
            let mut t = &schema;
            let mut held = None;
            for part in a.key.split('.') {
                held = t.get(part);
                match held {
                    Some(toml::Value::Table(inner)) => t = inner,
                    _ => break,
                }
            }
            if !held.is_some_and(toml::Value::is_integer) {
                return Ok(a.clone());
            }
            let values = a
                .values
                .iter()
                .map(|v| match v {
                    toml::Value::Float(f) if f.fract() == 0.0 && f.abs() < 9.0e15 => {
                        Ok(toml::Value::Integer(*f as i64))
                    }
                    toml::Value::Float(f) => Err(SweepError::BadSet {
                        arg: format!("{}={}", a.key, value_text(v)),
                        reason: format!("{} takes integers, and {f} is not one", a.key),
                    }),
                    other => Ok(other.clone()),
                })
                .collect::<Result<_, _>>()?;
            Ok(Axis {
                key: a.key.clone(),
                values,
            })
        })
        .collect()
}

/// The base config's table with the point's keys set.
fn point_table(base: &toml::Table, point: &Point) -> Result<toml::Table, String> {
    let mut t = base.clone();
    for (k, v) in point {
        set_key(&mut t, k, v.clone())?;
    }
    Ok(t)
}

/// The config of one point, checked as `run` would check it.
fn point_config(
    path: &Path,
    base: &toml::Table,
    point: &Point,
) -> Result<(Config, String), SweepError> {
    let err = |message: String| SweepError::Point {
        point: describe(point),
        message,
    };
    let t = point_table(base, point).map_err(err)?;
    let text = toml::to_string(&t).map_err(|e| err(e.to_string()))?;
    let cfg = Config::from_text(path, &text).map_err(|e| err(e.to_string()))?;
    Ok((cfg, text))
}

/// One run of the grid.
#[derive(Clone, Debug, Serialize)]
pub struct Row {
    /// Position in the grid (0-based, first axis slowest).
    pub index: usize,
    /// The swept keys' values.
    pub keys: BTreeMap<String, toml::Value>,
    /// What the run did (a [`Class`] name), `failed` when it could not run, or
    /// [`INTERRUPTED`] when SIGINT or SIGTERM stopped the sweep before the run or during it.
    pub class: String,
    /// Why it stopped.
    pub stop_cause: Option<String>,
    /// SYNCs sent late because the modeled bus could not carry a cycle's frames in the
    /// period (the run report's `late_syncs`): such a point is not realisable on that bus.
    pub late_syncs: Option<u64>,
    /// Into the settling band and staying \[s\].
    pub settling_time_s: Option<f64>,
    /// Error at the end \[rad\].
    pub final_error_rad: Option<f64>,
    /// Limit-cycle amplitude \[rad\] (none: no limit cycle).
    pub limit_cycle_amplitude_rad: Option<f64>,
    /// Limit-cycle period \[s\] (none: fewer than two periods seen, or no limit cycle).
    pub limit_cycle_period_s: Option<f64>,
    /// Time per partition \[s\], from the emulated plant's truth.
    pub partition_s: BTreeMap<String, f64>,
    /// Spectral radius of the sampled, delayed loop per partition, for the run's gains
    /// and period (the design report's `rho(T,d=1)`).
    pub rho: BTreeMap<String, f64>,
    /// Why the run failed (class `failed`).
    pub error: Option<String>,
}

/// The class of a run that SIGINT or SIGTERM stopped, or kept from starting: its figures,
/// of a run cut short, are not classified.
pub const INTERRUPTED: &str = "interrupted";

/// The design report's spectral radius per partition for `cfg`'s gains and period.
fn spectral_radii(cfg: &Config) -> Result<BTreeMap<String, f64>, String> {
    let g = gains_of(cfg).map_err(|e| e.to_string())?;
    let r = design::report_gains(&cfg.plant, &g, cfg.cycle.period_s());
    Ok(r.stability
        .iter()
        .map(|s| (s.partition.name().to_owned(), s.discrete_spectral_radius))
        .collect())
}

fn run_point(
    path: &Path,
    index: usize,
    point: &Point,
    cfg: &Config,
    text: &str,
    o: &Options,
) -> Row {
    let mut row = Row::failed(index, point);
    if let Some(cause) = run::signalled() {
        row.class = INTERRUPTED.into();
        row.error = Some(format!(
            "not run: the sweep was stopped by {}",
            cause.name()
        ));
        return row;
    }
    match spectral_radii(cfg) {
        Ok(r) => row.rho = r,
        Err(e) => row.error = Some(format!("design report: {e}")),
    }
    let mcap = o.out.join("runs").join(format!("{index:05}.mcap"));
    // A run that is not kept hands its records to the analysis as they are made: no MCAP
    // is written, read back and deleted.
    let taps = (!o.keep_runs).then(analyze::Taps::default);
    let report = match run::run(cfg, path, text, &overrides(o, &mcap, taps.as_ref())) {
        Ok(r) => r,
        Err(e) => {
            if e.signal().is_some() {
                row.class = INTERRUPTED.into();
            }
            row.error = Some(e.to_string());
            return row;
        }
    };
    row.stop_cause = Some(report.stop_cause.name().to_owned());
    row.late_syncs = Some(report.late_syncs);
    if matches!(report.stop_cause, StopCause::Sigint | StopCause::Sigterm) {
        row.class = INTERRUPTED.into();
        row.error = Some(format!(
            "stopped by {} after {} of its cycles",
            report.stop_cause.name(),
            report.cycles
        ));
        return row;
    }
    match analysed(&mcap, taps.as_ref(), &report, o) {
        Ok(a) => row.fill(a),
        Err(e) => row.error = Some(format!("analyze: {e}")),
    }
    row
}

/// A point's run: lockstep, its MCAP (or its taps), a JSON report, any duration asked.
fn overrides(o: &Options, mcap: &Path, taps: Option<&analyze::Taps>) -> Overrides {
    Overrides {
        pace: Some(Pace::Lockstep),
        duration_s: o.duration_s,
        mcap: Some(mcap.to_path_buf()),
        json: true,
        overwrite: true,
        taps: taps
            .cloned()
            .map(|t| std::sync::Arc::new(t) as std::sync::Arc<dyn run::RunTaps>),
        ..Overrides::default()
    }
}

/// The analysis of a point's run: of its taps' records, else of its MCAPs read back.
fn analysed(
    mcap: &Path,
    taps: Option<&analyze::Taps>,
    report: &run::RunReport,
    o: &Options,
) -> Result<analyze::Analysis, String> {
    let name = mcap.display().to_string();
    let (back, emu) = match taps {
        Some(t) => {
            let (daemon, emulator) = t.take();
            (daemon, report.emulator_mcap.is_some().then_some(emulator))
        }
        None => (
            analyze::read_path(mcap).map_err(|e| e.to_string())?,
            report
                .emulator_mcap
                .as_deref()
                .map(analyze::read_path)
                .transpose()
                .map_err(|e| e.to_string())?,
        ),
    };
    let emu_name = report
        .emulator_mcap
        .as_ref()
        .map(|p| p.display().to_string())
        .unwrap_or_default();
    analyze::analyze(
        (&name, &back),
        emu.as_ref().map(|e| (emu_name.as_str(), e)),
        AnalyzeOptions {
            band_fraction: o.band_fraction,
        },
    )
    .map_err(|e| e.to_string())
}

impl Row {
    /// Point `index` before its run: failed until the run and its analysis say otherwise.
    fn failed(index: usize, point: &Point) -> Self {
        Self {
            index,
            keys: point.iter().cloned().collect(),
            class: "failed".into(),
            stop_cause: None,
            late_syncs: None,
            settling_time_s: None,
            final_error_rad: None,
            limit_cycle_amplitude_rad: None,
            limit_cycle_period_s: None,
            partition_s: BTreeMap::new(),
            rho: BTreeMap::new(),
            error: None,
        }
    }

    /// The figures of its run's analysis.
    fn fill(&mut self, a: analyze::Analysis) {
        self.class = a.class.name().to_owned();
        self.settling_time_s = a.settling_time_s;
        self.final_error_rad = Some(a.final_error_rad);
        self.limit_cycle_amplitude_rad = a.limit_cycle.as_ref().map(|l| l.amplitude_rad);
        self.limit_cycle_period_s = a.limit_cycle.as_ref().and_then(|l| l.period_s);
        self.partition_s = a
            .partitions
            .unwrap_or_default()
            .into_iter()
            .map(|(k, v)| (k, v.seconds))
            .collect();
    }
}

/// What a sweep wrote.
#[derive(Debug)]
pub struct Outcome {
    /// One row per point, in grid order.
    pub rows: Vec<Row>,
    /// Files written.
    pub files: Vec<PathBuf>,
    /// Why there is no map, if there is none.
    pub no_map: Option<String>,
    /// SIGINT or SIGTERM stopped the sweep: the rows of the runs it stopped or kept from
    /// starting are [`INTERRUPTED`], and there is no map.
    pub interrupted: Option<StopCause>,
}

/// The logging of runs that are classified and not kept, where the config does not say
/// otherwise: no frames (the classification needs the cycles and the plant's truth, not
/// the frames: half of a cycle's records; kept runs log them, as `run` would) and no plant
/// events (it reads the plant's SYNC samples, not its events: 60 % of experiment 2's
/// emulator records). Such runs write no MCAP: their records go to the analysis
/// ([`analyze::Taps`]).
fn log_for_classification(base: &mut toml::Table) -> Result<(), String> {
    for key in ["frames", "plant_events"] {
        if base.get("logging").and_then(|l| l.get(key)).is_none() {
            set_key(base, &format!("logging.{key}"), toml::Value::Boolean(false))?;
        }
    }
    Ok(())
}

/// Runs the grid of `axes` over the config at `path` and writes the outputs to `o.out`.
pub fn sweep(path: &Path, axes: &[Axis], o: &Options) -> Result<Outcome, SweepError> {
    let (mut base, cfg) = base_table(path, axes)?;
    let axes = &integers_where_the_config_has_them(&cfg, axes)?;
    if !o.keep_runs {
        log_for_classification(&mut base).map_err(SweepError::Design)?;
    }
    let points = grid(axes);
    // Every point's config is checked before anything runs.
    let configs: Vec<(Config, String)> = points
        .iter()
        .map(|p| point_config(path, &base, p))
        .collect::<Result<_, _>>()?;
    // The output directory (with `runs/` for the kept runs) before anything runs: an
    // unwritable place fails now, not after the grid.
    let dir = if o.keep_runs {
        o.out.join("runs")
    } else {
        o.out.clone()
    };
    std::fs::create_dir_all(&dir).map_err(|e| SweepError::Write {
        path: dir.clone(),
        message: e.to_string(),
    })?;
    let bar = if o.progress {
        indicatif::ProgressBar::new(points.len() as u64)
    } else {
        indicatif::ProgressBar::hidden()
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{elapsed_precise} [{bar:40}] {pos}/{len} runs, {eta} left",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(o.jobs.max(1))
        .build()
        .map_err(|e| SweepError::Write {
            path: o.out.clone(),
            message: format!("thread pool: {e}"),
        })?;
    let rows: Vec<Row> = pool.install(|| {
        points
            .par_iter()
            .zip(configs.par_iter())
            .enumerate()
            .map(|(i, (p, (cfg, text)))| {
                let row = run_point(path, i, p, cfg, text, o);
                bar.inc(1);
                row
            })
            .collect()
    });
    bar.finish_and_clear();
    let mut files = vec![
        write_csv(&o.out, axes, &rows)?,
        write_json(&o.out, path, axes, &rows)?,
    ];
    let interrupted = run::signalled();
    if let Some(cause) = interrupted {
        let done = rows.iter().filter(|r| r.class != INTERRUPTED).count();
        return Ok(Outcome {
            no_map: Some(format!(
                "no map: the sweep was stopped by {} ({done} of {} runs done)",
                cause.name(),
                rows.len()
            )),
            rows,
            files,
            interrupted,
        });
    }
    let drawn = pool.install(|| map::draw(&o.out.join("sweep.png"), path, &base, axes, &rows));
    let no_map = match drawn {
        Ok(f) => {
            files.push(f);
            None
        }
        Err(map::NoMap::Skipped(why)) => Some(why),
        Err(map::NoMap::Failed(e)) => {
            return Err(SweepError::Write {
                path: o.out.join("sweep.png"),
                message: e,
            });
        }
    };
    Ok(Outcome {
        rows,
        files,
        no_map,
        interrupted,
    })
}

fn value_text(v: &toml::Value) -> String {
    match v {
        toml::Value::String(s) => s.clone(),
        other => other.to_string(),
    }
}

fn opt(v: Option<f64>) -> String {
    v.map(|v| format!("{v}")).unwrap_or_default()
}

fn write_csv(out: &Path, axes: &[Axis], rows: &[Row]) -> Result<PathBuf, SweepError> {
    let path = out.join("sweep.csv");
    let fail = |e: &dyn std::fmt::Display| SweepError::Write {
        path: path.clone(),
        message: e.to_string(),
    };
    let mut w = csv::Writer::from_path(&path).map_err(|e| fail(&e))?;
    let partitions: Vec<&str> = plant_model::Partition::ALL
        .iter()
        .map(|p| p.name())
        .collect();
    let mut header = vec!["index".to_owned()];
    header.extend(axes.iter().map(|a| a.key.clone()));
    header.extend(
        [
            "class",
            "stop_cause",
            "late_syncs",
            "settling_time_s",
            "final_error_rad",
            "limit_cycle_amplitude_rad",
            "limit_cycle_period_s",
        ]
        .map(str::to_owned),
    );
    header.extend(partitions.iter().map(|p| format!("time_{p}_s")));
    header.extend(partitions.iter().map(|p| format!("rho_{p}")));
    header.push("error".into());
    w.write_record(&header).map_err(|e| fail(&e))?;
    for r in rows {
        let mut rec = vec![r.index.to_string()];
        rec.extend(
            axes.iter()
                .map(|a| r.keys.get(&a.key).map(value_text).unwrap_or_default()),
        );
        rec.extend([
            r.class.clone(),
            r.stop_cause.clone().unwrap_or_default(),
            r.late_syncs.map(|n| n.to_string()).unwrap_or_default(),
            opt(r.settling_time_s),
            opt(r.final_error_rad),
            opt(r.limit_cycle_amplitude_rad),
            opt(r.limit_cycle_period_s),
        ]);
        rec.extend(
            partitions
                .iter()
                .map(|p| opt(r.partition_s.get(*p).copied())),
        );
        rec.extend(partitions.iter().map(|p| opt(r.rho.get(*p).copied())));
        rec.push(r.error.clone().unwrap_or_default());
        w.write_record(&rec).map_err(|e| fail(&e))?;
    }
    w.flush().map_err(|e| fail(&e))?;
    Ok(path)
}

fn write_json(
    out: &Path,
    config: &Path,
    axes: &[Axis],
    rows: &[Row],
) -> Result<PathBuf, SweepError> {
    let path = out.join("sweep.json");
    let doc = serde_json::json!({
        "config": config.display().to_string(),
        "axes": axes,
        "classes": Class::ALL.map(Class::name),
        "rows": rows,
    });
    let text = serde_json::to_string_pretty(&doc).map_err(|e| SweepError::Write {
        path: path.clone(),
        message: e.to_string(),
    })?;
    std::fs::write(&path, text + "\n").map_err(|e| SweepError::Write {
        path: path.clone(),
        message: e.to_string(),
    })?;
    Ok(path)
}

/// The worst spectral radius per partition at one point off the run grid (for the map's
/// rho = 1 boundary): the config with the point's keys, designed as a run would be.
pub(crate) fn radii_at(
    path: &Path,
    base: &toml::Table,
    point: &Point,
) -> Option<BTreeMap<String, f64>> {
    // As `point_config`, without the text a run records: the table is read as it is.
    let cfg = Config::from_table(path, point_table(base, point).ok()?).ok()?;
    spectral_radii(&cfg).ok()
}

#[cfg(test)]
mod tests;
