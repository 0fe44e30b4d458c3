//! `hil-daemon analyze`: step-response figures, limit-cycle detection, time per partition
//! (from the emulator's truth) and loop timing, from a run's MCAP files. A truncated file
//! (a crash) is analysed up to where it ends, and the result says so.

use std::collections::BTreeMap;

use std::sync::{Arc, Mutex};

use hil_log::{Tap, Visited, visit_messages};
use plant_emulator::record::EmulatorRecord;
use plant_model::Partition;
use serde::{Deserialize, Serialize};

use hil_daemon::cycle::Stats;
use hil_daemon::log::{DaemonRecord, DriveStateRecord};

/// Why a file could not be analysed.
#[derive(Debug, thiserror::Error)]
pub enum AnalyzeError {
    /// Not an MCAP file at all.
    #[error("{path}: not an MCAP file ({reason})")]
    NotMcap {
        /// The file.
        path: String,
        /// What the reader said.
        reason: String,
    },
    /// The log could not be read (no such file nor segments, or not readable).
    #[error(transparent)]
    Read(#[from] hil_log::ReadError),
    /// An MCAP without the daemon's cycle records.
    #[error("{path}: no /control/cycle messages: is this a hil-daemon run log?")]
    NoCycles {
        /// The file.
        path: String,
    },
    /// The emulator's log is not the run's.
    #[error(transparent)]
    NotTheRun(#[from] NotTheRun),
}

/// Why an emulator's log given beside a run's is not that run's (`analyze`, `export`).
#[derive(Debug, thiserror::Error)]
pub enum NotTheRun {
    /// The emulator's log holds no `/plant/sync` record at all.
    #[error("{path}: no /plant/sync messages: is this the emulator's log of the run?")]
    NoTruth {
        /// The file.
        path: String,
    },
    /// The two logs name different runs in their `run` metadata.
    #[error(
        "{emulator}: it is the log of run {emulator_id}, not of the run in {run} ({run_id}): is it another run's log?"
    )]
    OtherRunId {
        /// The emulator's file.
        emulator: String,
        /// The daemon's file.
        run: String,
        /// The emulator's log's run.
        emulator_id: String,
        /// The daemon's log's run.
        run_id: String,
    },
    /// The emulator's log holds no SYNC of the run: another run's log.
    #[error(
        "{emulator}: its /plant/sync records ({emulator_span}) are not from the run in {run} ({run_span}): is it another run's log?"
    )]
    OtherRun {
        /// The emulator's file.
        emulator: String,
        /// The daemon's file.
        run: String,
        /// When the emulator's SYNC records are (UTC).
        emulator_span: String,
        /// When the run's cycles are (UTC).
        run_span: String,
    },
}

/// The smallest peak-to-peak swing reported as a limit cycle \[rad\].
pub const MIN_LIMIT_CYCLE_PP_RAD: f64 = 1e-4;

/// Analysis settings.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Options {
    /// Settling band as a fraction of the step (0.02 = 2 %).
    pub band_fraction: f64,
}

impl Default for Options {
    fn default() -> Self {
        Self {
            band_fraction: 0.02,
        }
    }
}

/// A sustained oscillation at the end of the run.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct LimitCycle {
    /// Half the peak-to-peak position (detrended) \[rad\]; for a chatter seen only in the
    /// velocity, the estimate v P / 2 pi.
    pub amplitude_rad: f64,
    /// Half the peak-to-peak velocity \[rad/s\].
    pub velocity_amplitude_rad_per_s: f64,
    /// Period \[s\]: from one crossing of the swing's middle to the next in the same
    /// direction (same-phase events), averaged; `None` with fewer than two periods seen.
    pub period_s: Option<f64>,
    /// Whole periods seen between the first and the last same-direction crossing.
    pub periods_seen: u32,
    /// `oscillation`, or `stick-slip` when the motor sticks in every period.
    pub kind: &'static str,
}

/// Time spent in one partition.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct PartitionTime {
    /// Seconds (SYNC samples x period).
    pub seconds: f64,
    /// Fraction of the run.
    pub fraction: f64,
}

/// What `analyze` reports; the `--json` keys are these field names.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Analysis {
    /// A file ended early; the figures cover what it holds.
    pub truncated: bool,
    /// Cycles analysed.
    pub cycles: usize,
    /// Time covered \[s\].
    pub duration_s: f64,
    /// Final reference minus the initial position \[rad\].
    pub step_rad: f64,
    /// 10 % to 90 % of the step \[s\]; `null` if never reached.
    pub rise_time_s: Option<f64>,
    /// Peak beyond the reference, in % of the step.
    pub overshoot_percent: f64,
    /// The settling band \[rad\].
    pub band_rad: f64,
    /// Time from the step (`reference.start_s`) after which the error stays in the band
    /// \[s\]; `null` if it does not settle.
    pub settling_time_s: Option<f64>,
    /// Error at the last cycle \[rad\].
    pub final_error_rad: f64,
    /// A limit cycle at the end, if any.
    pub limit_cycle: Option<LimitCycle>,
    /// Time per partition, from the emulator's truth (`null` without its MCAP).
    pub partitions: Option<BTreeMap<String, PartitionTime>>,
    /// Wake latency \[us\].
    pub wake_latency_us: Stats,
    /// SYNC to feedback \[us\].
    pub sync_to_feedback_us: Stats,
    /// Compute \[us\].
    pub compute_us: Stats,
    /// Missed-feedback cycles.
    pub missed_feedback: u64,
    /// Overrun periods.
    pub overruns: u64,
    /// Lockstep: SYNCs sent after their period began, the modeled bus still carrying
    /// earlier frames (the period too short for a cycle's frames at the bus's bit rate).
    pub late_syncs: u64,
    /// Why the run stopped (`duration` for its normal end; `null` in logs that do not say).
    pub stop_cause: Option<String>,
    /// Fraction of the cycles of the run's last 30 % (at least 1 s) whose command was
    /// clamped at the torque limit.
    pub saturated_fraction: f64,
    /// What the run did, in one word (see [`Class`]).
    pub class: Class,
    /// The drive's EMCYs, in order.
    pub emcys: Vec<EmcySeen>,
    /// The controller's CAN error frames, counted by class.
    pub can_errors: BTreeMap<String, u64>,
}

/// One EMCY of a run, from `/drive/state`.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct EmcySeen {
    /// Seconds after the run's first cycle.
    pub t_s: f64,
    /// Error code.
    pub code: u16,
    /// Error register.
    pub register: u8,
    /// Its meaning (as logged).
    pub meaning: String,
}

#[derive(Debug, Deserialize)]
enum DriveStateRow {
    Emcy {
        code: u16,
        register: u8,
        #[serde(default)]
        meaning: String,
    },
    CanError {
        class: String,
    },
    #[serde(other)]
    Other,
}

/// What a run did, from its analysis: the classification of `analyze` and `sweep`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Class {
    /// Lockstep: the SYNC went out late in more than half of the cycles, the modeled bus
    /// still carrying the earlier cycle's frames. The period is too short for a cycle's
    /// frames at the bus's bit rate; the plant still advanced one period a SYNC, so what
    /// else the run did is what no such bus can give.
    Overbooked,
    /// Stopped before its end by a limit or a fault (`stop_cause` says which): diverged.
    Diverged,
    /// A stick-slip limit cycle: hunting around the target, stuck a tenth of the time
    /// or more.
    StickSlip,
    /// A sustained oscillation with the motor moving: chatter across the backlash gap
    /// (often with the command saturating at each crossing).
    Chatter,
    /// No sustained oscillation, but the command saturated in at least half of the
    /// final cycles.
    Saturated,
    /// Within the settling band to the end, no limit cycle.
    Settled,
    /// None of these: still outside the band at the end, no sustained oscillation.
    NotSettled,
}

impl Class {
    /// All classes, in precedence order.
    pub const ALL: [Class; 7] = [
        Class::Overbooked,
        Class::Diverged,
        Class::StickSlip,
        Class::Chatter,
        Class::Saturated,
        Class::Settled,
        Class::NotSettled,
    ];

    /// The name in JSON and CSV.
    pub fn name(self) -> &'static str {
        match self {
            Self::Overbooked => "overbooked",
            Self::Diverged => "diverged",
            Self::Saturated => "saturated",
            Self::StickSlip => "stick_slip",
            Self::Chatter => "chatter",
            Self::Settled => "settled",
            Self::NotSettled => "not_settled",
        }
    }
}

/// The class of a run, first match wins: its SYNC late in more than half of its
/// `cycles`: overbooked; stopped by anything but its duration or a signal: diverged; a
/// limit cycle: stick-slip or chatter by its kind; saturated in half of the final
/// cycles: saturated; in the band: settled; else not settled.
pub fn classify(
    late_syncs: u64,
    cycles: usize,
    stop_cause: Option<&str>,
    saturated_fraction: f64,
    limit_cycle: Option<&LimitCycle>,
    settling_time_s: Option<f64>,
) -> Class {
    if late_syncs.saturating_mul(2) > cycles as u64 {
        return Class::Overbooked;
    }
    if stop_cause.is_some_and(|c| !matches!(c, "duration" | "sigint" | "sigterm")) {
        return Class::Diverged;
    }
    match limit_cycle {
        Some(lc) if lc.kind == "stick-slip" => Class::StickSlip,
        Some(_) => Class::Chatter,
        None if saturated_fraction >= 0.5 => Class::Saturated,
        None if settling_time_s.is_some() => Class::Settled,
        None => Class::NotSettled,
    }
}

#[derive(Deserialize)]
struct Control {
    reference_rad: f64,
    command_nm: f64,
    #[serde(default)]
    saturated: bool,
}

#[derive(Deserialize)]
struct Cycle {
    t_s: f64,
    q_m: f64,
    qdot_m: f64,
    control: Control,
    feedback_ok: bool,
}

#[derive(Debug, Deserialize)]
struct Timing {
    /// `null` where nothing was measured: no deadline (asap, lockstep), no feedback.
    wake_latency_us: Option<f64>,
    sync_to_feedback_us: Option<f64>,
    compute_us: Option<f64>,
    missed_feedback: u64,
    overruns: u64,
    /// Logs written before it was recorded have none.
    #[serde(default)]
    late_syncs: u64,
}

/// The emulator's truth at a SYNC: what the partition times need, and what the plot
/// draws where the log has it.
#[derive(Clone, Copy, Debug, Deserialize)]
struct TruthRow {
    /// Its log time [ns since the Unix epoch] (not in the message: set as it is read).
    #[serde(skip)]
    at_ns: u64,
    t_s: f64,
    partition: Partition,
    q_m: Option<f64>,
    q_l: Option<f64>,
    gap_rad: Option<f64>,
    mode: Option<plant_model::BacklashMode>,
}

#[derive(Deserialize)]
struct SyncRow {
    truth: TruthRow,
}

/// One cycle as analysed (also what `--plot` draws).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Sample {
    /// Time \[s\].
    pub t_s: f64,
    /// Reference \[rad\].
    pub reference_rad: f64,
    /// Motor position \[rad\].
    pub q_m: f64,
    /// Motor velocity \[rad/s\].
    pub qdot_m: f64,
    /// Torque command \[Nm\].
    pub torque_nm: f64,
    /// The command was clamped at the torque limit.
    pub saturated: bool,
}

/// What [`analyze`] and the plot read of a run's logs, parsed as each log is read: a
/// long log's messages are not held, only what is kept of them (a 60 s run with every
/// record logged is about 0.7 M messages, an hour 40 M). Each of a run's two logs (the
/// daemon's, the emulator's) is read into one.
#[derive(Debug, Default)]
pub struct Recorded {
    /// `/control/cycle` with feedback, in order.
    samples: Vec<Sample>,
    /// Log time of the first `/control/cycle`, feedback or not.
    first_cycle_ns: Option<u64>,
    /// Log time of the last `/control/cycle`.
    last_cycle_ns: Option<u64>,
    /// `/loop/timing`.
    timing: Vec<Timing>,
    /// `/drive/state`'s EMCYs and error frames, with their log times.
    drive_state: Vec<(u64, DriveStateRow)>,
    /// `/plant/sync`'s truth.
    truth: Vec<TruthRow>,
    /// The metadata records.
    metadata: Vec<(String, BTreeMap<String, String>)>,
    /// The log ends early (a crash): what it holds was read.
    pub truncated: bool,
}

impl Recorded {
    /// Keeps what the analysis reads of one message; a record that does not parse is
    /// left out, as a reader of a crashed log must.
    fn push(&mut self, topic: &str, at: u64, data: &[u8]) {
        match topic {
            "/control/cycle" => {
                let sample = serde_json::from_slice::<Cycle>(data)
                    .ok()
                    .filter(|c| c.feedback_ok)
                    .map(|c| Sample {
                        t_s: c.t_s,
                        reference_rad: c.control.reference_rad,
                        q_m: c.q_m,
                        qdot_m: c.qdot_m,
                        torque_nm: c.control.command_nm,
                        saturated: c.control.saturated,
                    });
                self.cycle(at, sample);
            }
            "/loop/timing" => self.timing.extend(serde_json::from_slice(data).ok()),
            "/drive/state" => {
                if let Ok(r) = serde_json::from_slice::<DriveStateRow>(data) {
                    self.drive_state(at, r);
                }
            }
            "/plant/sync" => {
                self.truth.extend(
                    serde_json::from_slice::<SyncRow>(data)
                        .ok()
                        .map(|r| TruthRow {
                            at_ns: at,
                            ..r.truth
                        }),
                )
            }
            _ => {}
        }
    }

    /// A `/control/cycle` at `at`: its sample if it had feedback.
    fn cycle(&mut self, at: u64, sample: Option<Sample>) {
        self.first_cycle_ns.get_or_insert(at);
        self.last_cycle_ns = Some(at);
        self.samples.extend(sample);
    }

    /// A `/drive/state` record at `at`: the EMCYs and error frames are kept.
    fn drive_state(&mut self, at: u64, r: DriveStateRow) {
        if matches!(
            r,
            DriveStateRow::Emcy { .. } | DriveStateRow::CanError { .. }
        ) {
            self.drive_state.push((at, r));
        }
    }

    fn finish(mut self, v: Visited) -> Self {
        self.metadata = v.metadata;
        self.truncated = v.truncated;
        self
    }

    /// The emulator's truth at every SYNC, where the log has it: (t, q_M, q_L, gap d, in
    /// contact).
    pub fn truth(&self) -> Vec<(f64, f64, f64, f64, bool)> {
        self.truth
            .iter()
            .filter_map(|r| {
                Some((
                    r.t_s,
                    r.q_m?,
                    r.q_l?,
                    r.gap_rad?,
                    r.mode? == plant_model::BacklashMode::Contact,
                ))
            })
            .collect()
    }
}

/// Reads an MCAP (a truncated one up to where it ends); `path` names it in the error.
pub fn read(path: &str, bytes: &[u8]) -> Result<Recorded, AnalyzeError> {
    let mut r = Recorded::default();
    let v = visit_messages(bytes, &mut |t, at, d| r.push(t, at, d)).map_err(|e| {
        AnalyzeError::NotMcap {
            path: path.to_owned(),
            reason: e.to_string(),
        }
    })?;
    Ok(r.finish(v))
}

/// Reads the log at `path` as one run: the file, or where it does not exist its
/// segments (`path.000.mcap`, ... of a rotated log), a truncated one up to where it ends.
pub fn read_path(path: &std::path::Path) -> Result<Recorded, AnalyzeError> {
    let mut r = Recorded::default();
    let v = hil_log::visit_log(path, &mut |t, at, d| r.push(t, at, d))?;
    Ok(r.finish(v))
}

/// Where a run's records go in place of its two MCAPs when nothing else will read them
/// (a sweep's runs): each side's [`Recorded`], filled from the records as they are made,
/// as reading their logs back would fill it, without serialising, writing, reading and
/// parsing them (about half of a sweep's instructions).
#[derive(Clone, Debug, Default)]
pub struct Taps {
    daemon: Shared,
    emulator: Shared,
}

impl hil_daemon::run::RunTaps for Taps {
    fn daemon(&self) -> Box<dyn Tap<DaemonRecord>> {
        Box::new(self.daemon.clone())
    }

    fn emulator(&self) -> Box<dyn Tap<EmulatorRecord>> {
        Box::new(self.emulator.clone())
    }
}

impl Taps {
    /// What each side recorded (the daemon's, the emulator's), taken out: call it when the
    /// run's logs are finished.
    pub fn take(&self) -> (Recorded, Recorded) {
        (
            std::mem::take(&mut *self.daemon.lock()),
            std::mem::take(&mut *self.emulator.lock()),
        )
    }
}

/// One side's [`Recorded`], shared by its log's writer thread (the [`Tap`]) and the
/// [`Taps`] that take it out.
#[derive(Clone, Debug, Default)]
struct Shared(Arc<Mutex<Recorded>>);

impl Shared {
    fn lock(&self) -> std::sync::MutexGuard<'_, Recorded> {
        self.0.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn metadata(&self, name: &str, map: &BTreeMap<String, String>) {
        self.lock().metadata.push((name.to_owned(), map.clone()));
    }
}

impl Tap<DaemonRecord> for Shared {
    fn record(&mut self, r: &DaemonRecord) {
        let mut rec = self.lock();
        match r {
            DaemonRecord::Cycle(c, at) => rec.cycle(
                *at,
                c.feedback_ok.then_some(Sample {
                    t_s: c.t_s,
                    reference_rad: c.control.reference_rad,
                    q_m: c.q_m,
                    qdot_m: c.qdot_m,
                    torque_nm: c.control.command_nm,
                    saturated: c.control.saturated,
                }),
            ),
            DaemonRecord::Timing(t, _) => rec.timing.push(Timing {
                wake_latency_us: t.wake_latency_us,
                sync_to_feedback_us: t.sync_to_feedback_us,
                compute_us: t.compute_us,
                missed_feedback: t.missed_feedback,
                overruns: t.overruns,
                late_syncs: t.late_syncs,
            }),
            DaemonRecord::Drive(d, at) => {
                let row = match d {
                    DriveStateRecord::Emcy {
                        code,
                        register,
                        meaning,
                    } => DriveStateRow::Emcy {
                        code: *code,
                        register: *register,
                        meaning: (*meaning).to_owned(),
                    },
                    DriveStateRecord::CanError { class } => DriveStateRow::CanError {
                        class: (*class).to_owned(),
                    },
                    _ => DriveStateRow::Other,
                };
                rec.drive_state(*at, row);
            }
            DaemonRecord::Frame(_) | DaemonRecord::Log(..) => {}
        }
    }

    fn metadata(&mut self, name: &str, map: &BTreeMap<String, String>) {
        Shared::metadata(self, name, map);
    }
}

impl Tap<EmulatorRecord> for Shared {
    fn record(&mut self, r: &EmulatorRecord) {
        if let (Some(t), EmulatorRecord::Drive { at_ns, .. }) = (r.sync_truth(), r) {
            self.lock().truth.push(TruthRow {
                at_ns: *at_ns,
                t_s: t.t_s,
                partition: t.partition,
                q_m: Some(t.q_m),
                q_l: Some(t.q_l),
                gap_rad: Some(t.gap_rad),
                mode: Some(t.mode),
            });
        }
    }

    fn metadata(&mut self, name: &str, map: &BTreeMap<String, String>) {
        Shared::metadata(self, name, map);
    }
}

/// How far outside the run's cycles the emulator's SYNC records may lie and still be the
/// same run's: the safe stop's SYNCs come after the last cycle (up to its timeout), and two
/// processes' log clocks are each anchored to the Unix epoch once, at their start.
const SAME_RUN_SLACK_NS: u64 = 2_000_000_000;

pub use hil_daemon::log::{RUN_ID_KEY, RUN_METADATA};

/// The run a log names in its [`RUN_METADATA`] (the first, a rotated log has one in each
/// segment).
pub(crate) fn run_id(metadata: &[(String, BTreeMap<String, String>)]) -> Option<&str> {
    metadata
        .iter()
        .find(|(name, _)| name == RUN_METADATA)
        .and_then(|(_, m)| m.get(RUN_ID_KEY))
        .map(String::as_str)
}

/// Whether an emulator's log is the run's. Where both logs name their run (an embedded
/// drive's log does), the names must be the same. Otherwise (a standalone emulator's log)
/// some of its SYNC records must fall in the run's cycles (within [`SAME_RUN_SLACK_NS`]):
/// the records' log times are seen one by one as the log is read, and not held. One with
/// no SYNC record is no emulator log to analyse.
#[derive(Clone, Debug)]
pub(crate) struct SameRun {
    /// The run's first and last cycle's log times.
    cycles: Option<(u64, u64)>,
    /// The emulator's first and last SYNC record's log times.
    syncs: Option<(u64, u64)>,
    inside: bool,
}

impl SameRun {
    /// For a run whose cycles were logged from `first` to `last` (`None`: no cycles, any
    /// emulator log with SYNC records is taken).
    pub(crate) fn new(cycles: Option<(u64, u64)>) -> Self {
        Self {
            cycles,
            syncs: None,
            inside: false,
        }
    }

    /// The emulator logged a `/plant/sync` record at `at_ns`.
    pub(crate) fn sync(&mut self, at_ns: u64) {
        let (a, b) = self.syncs.unwrap_or((at_ns, at_ns));
        self.syncs = Some((a.min(at_ns), b.max(at_ns)));
        if let Some((first, last)) = self.cycles {
            let from = first.saturating_sub(SAME_RUN_SLACK_NS);
            let to = last.saturating_add(SAME_RUN_SLACK_NS);
            self.inside |= (from..=to).contains(&at_ns);
        }
    }

    /// The verdict, naming both files; `ids` are the runs the two logs name, where they do.
    pub(crate) fn check(
        &self,
        (run, run_id): (&str, Option<&str>),
        (emulator, emulator_id): (&str, Option<&str>),
    ) -> Result<(), NotTheRun> {
        let Some((e0, e1)) = self.syncs else {
            return Err(NotTheRun::NoTruth {
                path: emulator.to_owned(),
            });
        };
        if let (Some(r), Some(e)) = (run_id, emulator_id) {
            return match r == e {
                true => Ok(()),
                false => Err(NotTheRun::OtherRunId {
                    emulator: emulator.to_owned(),
                    run: run.to_owned(),
                    emulator_id: e.to_owned(),
                    run_id: r.to_owned(),
                }),
            };
        }
        let Some((first, last)) = self.cycles else {
            return Ok(());
        };
        if self.inside {
            return Ok(());
        }
        let span = |a: u64, b: u64| format!("{} to {}", utc(a), utc(b));
        Err(NotTheRun::OtherRun {
            emulator: emulator.to_owned(),
            run: run.to_owned(),
            emulator_span: span(e0, e1),
            run_span: span(first, last),
        })
    }
}

/// [`SameRun`] over the records read back.
fn same_run(run: (&str, &Recorded), emulator: (&str, &Recorded)) -> Result<(), NotTheRun> {
    let ((run_path, r), (emulator_path, e)) = (run, emulator);
    let mut same = SameRun::new(r.first_cycle_ns.zip(r.last_cycle_ns));
    for t in &e.truth {
        same.sync(t.at_ns);
    }
    same.check(
        (run_path, run_id(&r.metadata)),
        (emulator_path, run_id(&e.metadata)),
    )
}

/// A log time as UTC, to the millisecond.
fn utc(ns: u64) -> String {
    let t = std::time::UNIX_EPOCH + std::time::Duration::from_nanos(ns);
    humantime::format_rfc3339_millis(t).to_string()
}

/// The cycle samples (those with feedback) of a daemon log read from `path`.
pub fn samples<'a>(path: &str, r: &'a Recorded) -> Result<&'a [Sample], AnalyzeError> {
    if r.samples.is_empty() {
        return Err(AnalyzeError::NoCycles {
            path: path.to_owned(),
        });
    }
    Ok(&r.samples)
}

/// An oscillation found in one series: its swing, and its period from same-phase events.
struct Swing {
    pp: f64,
    period: Option<f64>,
    periods: u32,
}

/// Swing and period of a series less its least-squares line, if it swings by more than
/// `min_pp` and crosses its middle (with hysteresis) at least four times. The period is
/// measured between crossings in the same direction: a stick-slip cycle spends unequal
/// times on its two sides, so half-periods between alternate crossings do not average to
/// half the period over a few cycles.
fn oscillation(r: &[(f64, f64)], min_pp: f64) -> Option<Swing> {
    if r.len() < 8 {
        return None;
    }
    let d = detrended(r);
    let pp = swing(&d);
    if pp.is_nan() || pp <= min_pp {
        return None;
    }
    let lo = d.iter().map(|x| x.1).fold(f64::INFINITY, f64::min);
    let (mid, h) = (lo + pp / 2.0, pp * 0.25);
    let mut above: Option<bool> = None;
    let mut crossings = Vec::new();
    for &(t, v) in &d {
        let state = if v > mid + h {
            Some(true)
        } else if v < mid - h {
            Some(false)
        } else {
            None
        };
        if let Some(st) = state {
            if above.is_some_and(|a| a != st) {
                crossings.push(t);
            }
            above = Some(st);
        }
    }
    if crossings.len() < 4 {
        return None;
    }
    // Sustained: the last third still swings by at least half as much (a decaying
    // response does not).
    let t_last_third = d[d.len() - 1].0 - (d[d.len() - 1].0 - d[0].0) / 3.0;
    let tail: Vec<(f64, f64)> = d.iter().copied().filter(|x| x.0 >= t_last_third).collect();
    if swing(&tail) < 0.5 * pp {
        return None;
    }
    let periods = (crossings.len() - 1) / 2;
    let period = (periods >= 2).then(|| (crossings[2 * periods] - crossings[0]) / periods as f64);
    Some(Swing {
        pp,
        period,
        periods: periods as u32,
    })
}

/// The series less its least-squares line: a slow drift neither hides an oscillation
/// riding on it nor counts as one.
fn detrended(r: &[(f64, f64)]) -> Vec<(f64, f64)> {
    let n = r.len() as f64;
    let mt = r.iter().map(|x| x.0).sum::<f64>() / n;
    let mv = r.iter().map(|x| x.1).sum::<f64>() / n;
    let stt: f64 = r.iter().map(|x| (x.0 - mt).powi(2)).sum();
    let slope = if stt > 0.0 {
        r.iter().map(|x| (x.0 - mt) * (x.1 - mv)).sum::<f64>() / stt
    } else {
        0.0
    };
    r.iter()
        .map(|x| (x.0, x.1 - mv - slope * (x.0 - mt)))
        .collect()
}

/// Peak-to-peak of a series.
fn swing(r: &[(f64, f64)]) -> f64 {
    let (lo, hi) = r
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), x| {
            (lo.min(x.1), hi.max(x.1))
        });
    hi - lo
}

/// The smallest velocity swing reported as a limit cycle \[rad/s\]; above measurement noise.
pub const MIN_LIMIT_CYCLE_VELOCITY_PP: f64 = 0.05;

/// Detects a sustained oscillation from `from` (default: the last 30 % of the run, at
/// least 1 s) to the end, in the position or in the velocity: a chatter at half the sample rate aliases to
/// almost nothing in the sampled position while the sampled velocity alternates.
pub fn limit_cycle(s: &[Sample], min_pp: f64, from: Option<f64>) -> Option<LimitCycle> {
    let end = s.last()?.t_s;
    let span = end - s.first()?.t_s;
    let from = from.unwrap_or(end - (span * 0.3).max(1.0).min(span));
    let w: Vec<&Sample> = s.iter().filter(|x| x.t_s >= from).collect();
    let q: Vec<(f64, f64)> = w.iter().map(|x| (x.t_s, x.q_m)).collect();
    let v: Vec<(f64, f64)> = w.iter().map(|x| (x.t_s, x.qdot_m)).collect();
    let velocity_amplitude = swing(&detrended(&v)) / 2.0;
    let (amplitude_rad, seen) = match (
        oscillation(&q, min_pp),
        oscillation(&v, MIN_LIMIT_CYCLE_VELOCITY_PP),
    ) {
        (Some(sw), _) => (sw.pp / 2.0, sw),
        // Seen in the velocity only: the sampled position aliases, so estimate the position
        // amplitude of a sinusoid with this velocity amplitude and period, v P / 2 pi (which
        // needs the period: a chatter is thousands of periods long).
        (None, Some(sw)) => (velocity_amplitude * sw.period? / std::f64::consts::TAU, sw),
        (None, None) => return None,
    };
    let stuck = w.iter().filter(|x| x.qdot_m == 0.0).count();
    let kind = if stuck * 10 >= w.len() {
        "stick-slip"
    } else {
        "oscillation"
    };
    Some(LimitCycle {
        amplitude_rad,
        velocity_amplitude_rad_per_s: velocity_amplitude,
        period_s: seen.period,
        periods_seen: seen.periods,
        kind,
    })
}

/// When the reference starts to move \[s of the run\]: `reference.start_s` of the config the
/// log holds (its `config` metadata), read as the run read it (`ReferenceConfig`, with its
/// default where the config leaves it out); `None` for a log without the config.
fn reference_start(metadata: &[(String, BTreeMap<String, String>)]) -> Option<f64> {
    let text = metadata
        .iter()
        .find(|(name, _)| name == "config")
        .and_then(|(_, m)| m.get("toml"))?;
    let config: toml::Table = toml::from_str(text).ok()?;
    let reference = match config.get("reference") {
        None => hil_daemon::config::ReferenceConfig::default(),
        Some(r) => r.clone().try_into().ok()?,
    };
    Some(reference.start_s)
}

/// Analyses a daemon MCAP, and the emulator's when given.
pub fn analyze(
    daemon: (&str, &Recorded),
    emulator: Option<(&str, &Recorded)>,
    o: Options,
) -> Result<Analysis, AnalyzeError> {
    let (path, back) = daemon;
    let s = samples(path, back)?;
    if let Some((emulator_path, e)) = emulator {
        same_run((path, back), (emulator_path, e))?;
    }
    let emulator = emulator.map(|(_, e)| e);
    let truncated = back.truncated || emulator.is_some_and(|e| e.truncated);
    let first = s[0];
    let last = s[s.len() - 1];
    let r = StepResponse::of(s, reference_start(&back.metadata), o.band_fraction);
    let timing = &back.timing;
    let period = if s.len() > 1 {
        (last.t_s - first.t_s) / (s.len() - 1) as f64
    } else {
        0.0
    };
    let partitions = emulator.map(|e| time_in_partitions(back, e, period));
    // 0.1 mrad: a tenth of the paper's backlash gap, so chatter inside the gap counts.
    // From the first crossing of the reference, where hunting can start: a stick-slip
    // hunt can take tens of seconds a period.
    let limit_cycle = limit_cycle(s, MIN_LIMIT_CYCLE_PP_RAD, r.first_crossing_s);
    let stop_cause = stop_cause(back);
    let (emcys, can_errors) = drive_events(back);
    let saturated_fraction = saturated_fraction(s);
    let late_syncs = timing.last().map_or(0, |t| t.late_syncs);
    let class = classify(
        late_syncs,
        s.len(),
        stop_cause.as_deref(),
        saturated_fraction,
        limit_cycle.as_ref(),
        r.settling_time_s,
    );
    Ok(Analysis {
        truncated,
        cycles: s.len(),
        duration_s: last.t_s - first.t_s,
        step_rad: r.step_rad,
        rise_time_s: r.rise_time_s,
        overshoot_percent: r.overshoot_percent,
        band_rad: r.band_rad,
        settling_time_s: r.settling_time_s,
        final_error_rad: last.reference_rad - last.q_m,
        limit_cycle,
        partitions,
        wake_latency_us: Stats::of(timing.iter().filter_map(|t| t.wake_latency_us).collect()),
        sync_to_feedback_us: Stats::of(
            timing
                .iter()
                .filter_map(|t| t.sync_to_feedback_us)
                .collect(),
        ),
        compute_us: Stats::of(timing.iter().filter_map(|t| t.compute_us).collect()),
        missed_feedback: timing.last().map_or(0, |t| t.missed_feedback),
        overruns: timing.last().map_or(0, |t| t.overruns),
        late_syncs,
        stop_cause,
        saturated_fraction,
        class,
        emcys,
        can_errors,
    })
}

/// A step response's figures, from the run's samples.
struct StepResponse {
    /// The step: the last reference less the first position \[rad\].
    step_rad: f64,
    /// 10 % to 90 % of the step \[s\].
    rise_time_s: Option<f64>,
    /// The peak beyond the step, in per cent of it.
    overshoot_percent: f64,
    /// The settling band: `band_fraction` of the step \[rad\].
    band_rad: f64,
    /// From the step until the error stays inside the band \[s\]; `None`: it never does.
    settling_time_s: Option<f64>,
    /// When the position first reached the reference \[s\].
    first_crossing_s: Option<f64>,
}

impl StepResponse {
    /// The figures of `s`, a step at `step_at` (the reference's start; else the first
    /// sample's time), settled inside `band_fraction` of the step.
    fn of(s: &[Sample], step_at: Option<f64>, band_fraction: f64) -> Self {
        let first = s[0];
        let last = s[s.len() - 1];
        let step = last.reference_rad - first.q_m;
        let dir = if step < 0.0 { -1.0 } else { 1.0 };
        let progress = |x: &Sample| (x.q_m - first.q_m) * dir;
        let reached = |fraction: f64| {
            s.iter()
                .find(|x| progress(x) >= fraction * step.abs())
                .map(|x| x.t_s)
        };
        let peak = s.iter().map(progress).fold(f64::NEG_INFINITY, f64::max);
        let overshoot = if step != 0.0 {
            ((peak - step.abs()) / step.abs() * 100.0).max(0.0)
        } else {
            0.0
        };
        let band = band_fraction * step.abs();
        let outside = s
            .iter()
            .rposition(|x| (x.reference_rad - x.q_m).abs() > band);
        // From the step: a reference that starts later (`reference.start_s`) does not count
        // its wait as settling (the rise time is a difference of two times already).
        let step_at = step_at.unwrap_or(first.t_s).max(first.t_s);
        let settling = match outside {
            None => Some(first.t_s),
            Some(i) if i + 1 < s.len() => Some(s[i + 1].t_s),
            Some(_) => None,
        }
        .map(|t| (t - step_at).max(0.0));
        Self {
            step_rad: step,
            rise_time_s: reached(0.1).zip(reached(0.9)).map(|(a, b)| b - a),
            overshoot_percent: overshoot,
            band_rad: band,
            settling_time_s: settling,
            first_crossing_s: s
                .iter()
                .find(|x| (x.reference_rad - x.q_m) * dir <= 0.0 && progress(x) > 0.0)
                .map(|x| x.t_s),
        }
    }
}

/// The cause the daemon's `stop` metadata names (the last one).
fn stop_cause(back: &Recorded) -> Option<String> {
    back.metadata
        .iter()
        .rev()
        .find(|(name, _)| name == "stop")
        .and_then(|(_, m)| m.get("cause").cloned())
}

/// The fraction of the run's tail (its last 30 %, at least 1 s) the command spent
/// saturated.
fn saturated_fraction(s: &[Sample]) -> f64 {
    let (first, last) = (s[0], s[s.len() - 1]);
    let tail_from = last.t_s - ((last.t_s - first.t_s) * 0.3).max(1.0);
    let tail: Vec<&Sample> = s.iter().filter(|x| x.t_s >= tail_from).collect();
    tail.iter().filter(|x| x.saturated).count() as f64 / tail.len().max(1) as f64
}

/// The time the plant spent in each partition during the run's cycles, from the
/// emulator's SYNC samples.
fn time_in_partitions(
    back: &Recorded,
    e: &Recorded,
    period: f64,
) -> BTreeMap<String, PartitionTime> {
    // The run's SYNCs: from a period before its first cycle (that cycle's SYNC is
    // logged before the cycle) to its last cycle; not the safe stop's after it, nor
    // another run's in the same emulator log (a standalone emulator serves many).
    let (first_ns, last_ns) = (
        back.first_cycle_ns.unwrap_or(0),
        back.last_cycle_ns.unwrap_or(u64::MAX),
    );
    let from = first_ns.saturating_sub((period * 1e9) as u64);
    let mut rows = e
        .truth
        .iter()
        .filter(|r| (from..=last_ns).contains(&r.at_ns))
        .peekable();
    // Each SYNC sample's partition holds until the next sample, in the plant's
    // own time (a skipped or late SYNC does not stretch or shrink it); the last
    // sample holds as long as the one before it.
    let mut seconds: BTreeMap<String, f64> = Partition::ALL
        .iter()
        .map(|p| (p.name().to_owned(), 0.0))
        .collect();
    let mut held = period;
    while let Some(row) = rows.next() {
        if let Some(next) = rows.peek() {
            held = next.t_s - row.t_s;
        }
        *seconds.entry(row.partition.name().to_owned()).or_default() += held.max(0.0);
    }
    let total: f64 = seconds.values().sum();
    seconds
        .into_iter()
        .map(|(k, sec)| {
            (
                k,
                PartitionTime {
                    seconds: sec,
                    fraction: if total > 0.0 { sec / total } else { 0.0 },
                },
            )
        })
        .collect()
}

/// The drive's EMCYs (timed from the first cycle) and error frames by class.
fn drive_events(back: &Recorded) -> (Vec<EmcySeen>, BTreeMap<String, u64>) {
    let t0_ns = back.first_cycle_ns.unwrap_or(0);
    let (mut emcys, mut can_errors) = (Vec::new(), BTreeMap::new());
    for (at, row) in &back.drive_state {
        match row {
            DriveStateRow::Emcy {
                code,
                register,
                meaning,
            } => emcys.push(EmcySeen {
                t_s: (*at as f64 - t0_ns as f64) * 1e-9,
                code: *code,
                register: *register,
                meaning: meaning.clone(),
            }),
            DriveStateRow::CanError { class } => {
                *can_errors.entry(class.clone()).or_insert(0) += 1;
            }
            DriveStateRow::Other => {}
        }
    }
    (emcys, can_errors)
}

/// The human-readable report.
pub fn render(a: &Analysis) -> String {
    let opt = |v: Option<f64>| v.map_or_else(|| "never".to_owned(), |v| format!("{v:.4} s"));
    let mut s = String::new();
    if a.truncated {
        s.push_str("WARNING: a log ends early (crash?): the figures cover what it holds\n");
    }
    s.push_str(&format!(
        "{} cycles over {:.3} s, step {:+.4} rad\n",
        a.cycles, a.duration_s, a.step_rad
    ));
    s.push_str(&format!(
        "rise time (10-90 %) {}, overshoot {:.2} %\n",
        opt(a.rise_time_s),
        a.overshoot_percent
    ));
    s.push_str(&format!(
        "settling into +-{:.4} rad: {}\n",
        a.band_rad,
        opt(a.settling_time_s)
    ));
    s.push_str(&format!("final error {:+.6} rad\n", a.final_error_rad));
    s.push_str(&format!(
        "class: {} (stopped by {}, saturated in {:.0} % of the final cycles)\n",
        a.class.name(),
        a.stop_cause.as_deref().unwrap_or("?"),
        a.saturated_fraction * 100.0
    ));
    for e in &a.emcys {
        s.push_str(&format!(
            "EMCY at {:+.3} s: 0x{:04X} {} (error register 0x{:02X} [{}])\n",
            e.t_s,
            e.code,
            e.meaning,
            e.register,
            can_protocol::emcy::register_names(e.register)
        ));
    }
    if !a.can_errors.is_empty() {
        s.push_str(&format!(
            "CAN error frames: {}\n",
            a.can_errors
                .iter()
                .map(|(k, n)| format!("{n} {k}"))
                .collect::<Vec<_>>()
                .join(", ")
        ));
    }
    match &a.limit_cycle {
        Some(l) => s.push_str(&format!(
            "limit cycle: {} of amplitude {:.6} rad, {}\n",
            l.kind,
            l.amplitude_rad,
            match l.period_s {
                Some(p) => format!("period {p:.4} s ({} periods seen)", l.periods_seen),
                None => format!(
                    "period: not enough periods ({} seen; run longer)",
                    l.periods_seen
                ),
            }
        )),
        None => s.push_str("no limit cycle at the end of the run\n"),
    }
    if let Some(p) = &a.partitions {
        s.push_str("time per partition:");
        for (k, v) in p {
            s.push_str(&format!(
                "  {k} {:.3} s ({:.1} %)",
                v.seconds,
                v.fraction * 100.0
            ));
        }
        s.push('\n');
        // An emulator log that ends early (cut, or recovered from a cut) covers only part
        // of the run: its fractions are of that part.
        let covered: f64 = p.values().map(|v| v.seconds).sum();
        if covered + 0.01 < a.duration_s {
            s.push_str(&format!(
                "  (the emulator's log covers {covered:.3} s of the run's {:.3} s: the fractions are of that)\n",
                a.duration_s
            ));
        }
    }
    let row = |n: &str, t: &Stats| match t.figures() {
        Some((_, p50, p99, max)) => {
            format!("  {n:<17} p50 {p50:>8.1}  p99 {p99:>8.1}  max {max:>8.1} us\n")
        }
        None => format!("  {n:<17} none\n"),
    };
    s.push_str(&format!(
        "timing (missed feedback {}, overruns {}):\n",
        a.missed_feedback, a.overruns
    ));
    s.push_str(&row("wake latency", &a.wake_latency_us));
    s.push_str(&row("SYNC to feedback", &a.sync_to_feedback_us));
    s.push_str(&row("compute", &a.compute_us));
    s.extend(hil_daemon::cycle::late_syncs_line(a.late_syncs));
    s
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    fn second_order(zeta: f64, wn: f64, n: usize, dt: f64) -> Vec<Sample> {
        // Unit step response of wn^2 / (s^2 + 2 zeta wn s + wn^2), underdamped, closed form.
        let wd = wn * (1.0 - zeta * zeta).sqrt();
        let phi = (1.0 - zeta * zeta).sqrt().atan2(zeta);
        (0..n)
            .map(|k| {
                let t = k as f64 * dt;
                let q = 1.0
                    - (-zeta * wn * t).exp() / (1.0 - zeta * zeta).sqrt() * (wd * t + phi).sin();
                Sample {
                    t_s: t,
                    reference_rad: 1.0,
                    q_m: q,
                    qdot_m: 0.1,
                    torque_nm: 0.0,
                    saturated: false,
                }
            })
            .collect()
    }

    #[test]
    fn limit_cycle_found_in_a_sustained_oscillation_only() {
        let osc: Vec<Sample> = (0..5000)
            .map(|k| {
                let t = k as f64 * 1e-3;
                Sample {
                    t_s: t,
                    reference_rad: 1.0,
                    q_m: 1.0 + 0.01 * (std::f64::consts::TAU * t / 0.2).sin(),
                    qdot_m: 1.0,
                    torque_nm: 0.0,
                    saturated: false,
                }
            })
            .collect();
        let l = limit_cycle(&osc, 1e-4, None).unwrap();
        assert!((l.amplitude_rad - 0.01).abs() < 2e-4, "{l:?}");
        assert!((l.period_s.unwrap() - 0.2).abs() < 0.005, "{l:?}");
        // The last 1.5 s: 7.5 periods, 6 whole ones between same-direction crossings.
        assert_eq!(l.periods_seen, 6, "{l:?}");
        assert_eq!(l.kind, "oscillation");
        // The same riding on a slow drift is still found; the drift alone is not one.
        let drifting: Vec<Sample> = osc
            .iter()
            .map(|x| Sample {
                q_m: x.q_m - 0.02 * x.t_s,
                ..*x
            })
            .collect();
        let l = limit_cycle(&drifting, 1e-4, None).unwrap();
        assert!((l.amplitude_rad - 0.01).abs() < 1e-3, "{l:?}");
        let drift: Vec<Sample> = osc
            .iter()
            .map(|x| Sample {
                q_m: 1.0 - 0.02 * x.t_s,
                ..*x
            })
            .collect();
        assert_eq!(limit_cycle(&drift, 1e-4, None), None);
        // A chatter at half the sample rate: the sampled velocity alternates, the sampled
        // position hardly moves (it aliases); still a limit cycle.
        let chatter: Vec<Sample> = (0..5000)
            .map(|k| Sample {
                t_s: k as f64 * 1e-3,
                reference_rad: 1.0,
                q_m: 0.999,
                qdot_m: if k % 2 == 0 { 2.0 } else { -2.0 },
                torque_nm: 0.0,
                saturated: false,
            })
            .collect();
        let l = limit_cycle(&chatter, 1e-4, None).unwrap();
        assert!(
            (l.period_s.unwrap() - 2e-3).abs() < 1e-4
                && (l.velocity_amplitude_rad_per_s - 2.0).abs() < 1e-2,
            "{l:?}"
        );
        // A damped step response has settled by the end: no limit cycle.
        assert_eq!(
            limit_cycle(&second_order(0.5, 10.0, 5000, 1e-3), 1e-4, Some(0.2)),
            None
        );
    }

    /// Stick-slip with unequal sides: stuck 12 s above the target, 5 s below (period 17 s).
    fn stick_slip(seconds: f64) -> Vec<Sample> {
        (0..(seconds * 1000.0) as usize)
            .map(|k| {
                let t = k as f64 * 1e-3;
                let phase = t % 17.0;
                let (q_m, qdot_m) = match phase {
                    p if p < 0.2 => (1.02 - 0.2 * p, -0.2),
                    p if p < 12.0 => (0.98, 0.0),
                    p if p < 12.2 => (0.98 + 0.2 * (p - 12.0), 0.2),
                    _ => (1.02, 0.0),
                };
                Sample {
                    t_s: t,
                    reference_rad: 1.0,
                    q_m,
                    qdot_m,
                    torque_nm: 0.0,
                    saturated: false,
                }
            })
            .collect()
    }

    #[test]
    fn stick_slip_period_from_same_phase_events() {
        // Alternate crossings are 12 s and 5 s apart: averaging half-periods over 3.5
        // cycles gave (12 + 5 + 12 + 5 + 12 + 5 + 12) / 7 x 2 = 18.3 s, not 17.
        let l = limit_cycle(&stick_slip(70.0), 1e-4, Some(0.0)).unwrap();
        assert_eq!(l.kind, "stick-slip");
        // Crossings at 0.1 (down), 12.1 (up), 17.1, ..., 68.1 s: four whole periods.
        assert_eq!(l.periods_seen, 4, "{l:?}");
        assert!((l.period_s.unwrap() - 17.0).abs() < 0.02, "{l:?}");
        // Half the detrended swing: the line fit of an asymmetric cycle tilts it a little.
        assert!((0.02..0.026).contains(&l.amplitude_rad), "{l:?}");
        // Fewer than two whole periods: a limit cycle, but no period.
        let l = limit_cycle(&stick_slip(30.0), 1e-4, Some(0.0)).unwrap();
        assert_eq!((l.period_s, l.periods_seen), (None, 1), "{l:?}");
        let a = Analysis {
            truncated: false,
            cycles: 30_000,
            duration_s: 30.0,
            step_rad: 1.0,
            rise_time_s: None,
            overshoot_percent: 2.0,
            band_rad: 0.02,
            settling_time_s: None,
            final_error_rad: 0.02,
            limit_cycle: Some(l),
            partitions: None,
            wake_latency_us: Stats::default(),
            sync_to_feedback_us: Stats::default(),
            compute_us: Stats::default(),
            missed_feedback: 0,
            overruns: 0,
            late_syncs: 0,
            stop_cause: Some("duration".into()),
            saturated_fraction: 0.0,
            class: Class::StickSlip,
            emcys: vec![EmcySeen {
                t_s: 1.5,
                code: 0x2310,
                register: 0x03,
                meaning: "continuous overcurrent".into(),
            }],
            can_errors: BTreeMap::from([("bus_off".to_owned(), 1)]),
        };
        let text = render(&a);
        assert!(
            text.contains("EMCY at +1.500 s: 0x2310 continuous overcurrent (error register 0x03 [generic, current])")
                && text.contains("CAN error frames: 1 bus_off"),
            "{text}"
        );
        assert!(
            render(&a).contains("not enough periods (1 seen"),
            "{}",
            render(&a)
        );
    }

    #[test]
    fn the_class_follows_the_precedence_of_its_rules() {
        let lc = |kind| LimitCycle {
            amplitude_rad: 0.01,
            velocity_amplitude_rad_per_s: 0.1,
            period_s: Some(1.0),
            periods_seen: 3,
            kind,
        };
        let (stick, osc) = (lc("stick-slip"), lc("oscillation"));
        let c = |stop, sat, lc, settled| classify(0, 1000, stop, sat, lc, settled);
        assert_eq!(
            classify(501, 1000, Some("position_limit"), 0.0, None, Some(1.0)),
            Class::Overbooked
        );
        assert_eq!(
            classify(500, 1000, Some("duration"), 0.0, None, Some(1.0)),
            Class::Settled
        );
        assert_eq!(
            c(Some("position_limit"), 0.0, None, Some(1.0)),
            Class::Diverged
        );
        assert_eq!(
            c(Some("no_feedback"), 1.0, Some(&osc), None),
            Class::Diverged
        );
        assert_eq!(
            c(Some("duration"), 0.9, Some(&stick), None),
            Class::StickSlip
        );
        assert_eq!(c(Some("sigint"), 0.9, Some(&osc), None), Class::Chatter);
        assert_eq!(c(Some("duration"), 0.5, None, Some(1.0)), Class::Saturated);
        assert_eq!(c(Some("duration"), 0.49, None, Some(1.0)), Class::Settled);
        assert_eq!(c(None, 0.0, None, None), Class::NotSettled);
        let names: Vec<_> = Class::ALL
            .iter()
            .map(|c| serde_json::to_value(c).unwrap())
            .collect();
        assert_eq!(
            names,
            Class::ALL
                .map(|c| serde_json::Value::from(c.name()))
                .to_vec()
        );
    }

    /// A daemon MCAP holding `samples` as `/control/cycle` records, and its bytes.
    fn mcap_of(samples: &[Sample], name: &str) -> (std::path::PathBuf, Vec<u8>) {
        mcap_from(samples, name, 0)
    }

    /// [`mcap_of`], each cycle logged at `from_ns` plus its time.
    fn mcap_from(samples: &[Sample], name: &str, from_ns: u64) -> (std::path::PathBuf, Vec<u8>) {
        use hil_daemon::controller::ControlOutput;
        use hil_daemon::log::{self, CycleRecord, DaemonRecord};
        use hil_log::McapLog;
        let path = std::env::temp_dir().join(format!("analyze-{name}-{}.mcap", std::process::id()));
        let mcap = McapLog::<DaemonRecord>::create(&path, log::channels(), 1 << 16).unwrap();
        let tx = mcap.sender();
        for (k, x) in samples.iter().enumerate() {
            let control = ControlOutput {
                reference_rad: x.reference_rad,
                error_rad: x.reference_rad - x.q_m,
                integral_rad_s: 0.0,
                command_unsat_nm: 0.0,
                command_nm: 0.0,
                saturated: false,
            };
            let rec = CycleRecord {
                cycle: k as u64,
                t_s: x.t_s,
                q_m: x.q_m,
                qdot_m: x.qdot_m,
                control,
                torque_cmd_permille: 0,
                torque_actual_permille: 0,
                statusword: 0x0237,
                state: None,
                state_code: -1,
                feedback_ok: true,
            };
            tx.log(DaemonRecord::Cycle(
                rec,
                from_ns + (x.t_s * 1e9).round() as u64,
            ));
        }
        drop(tx);
        mcap.finish().unwrap();
        let bytes = std::fs::read(&path).unwrap();
        (path, bytes)
    }

    #[test]
    fn step_figures_of_a_known_second_order_response() {
        // zeta = 0.5, wn = 10 rad/s, unit step, sampled at 1 kHz for 5 s. References from
        // the closed form at 1 us resolution (NumPy): rise 10-90 % 0.163758 s, 2 % settling
        // 0.807635 s, overshoot 16.3034 % (= exp(-pi zeta / sqrt(1 - zeta^2))).
        let s = second_order(0.5, 10.0, 5000, 1e-3);
        let (path, bytes) = mcap_of(&s, "step");
        let a = analyze(
            ("step", &read("step", &bytes).unwrap()),
            None,
            Options::default(),
        )
        .unwrap();
        assert!(!a.truncated);
        assert_eq!(a.cycles, 5000);
        assert!((a.rise_time_s.unwrap() - 0.163758).abs() < 1.5e-3, "{a:?}");
        assert!(
            (a.settling_time_s.unwrap() - 0.807635).abs() < 1.5e-3,
            "{a:?}"
        );
        assert!((a.overshoot_percent - 16.3034).abs() < 0.05, "{a:?}");
        assert!(a.final_error_rad.abs() < 1e-6);
        assert_eq!(a.limit_cycle, None);
        // Cut short, as a crash leaves it: analysed up to the cut, with the warning.
        let cut = &bytes[..bytes.len() * 2 / 3];
        match read("cut", cut).and_then(|b| analyze(("cut", &b), None, Options::default())) {
            Ok(a) => {
                assert!(a.truncated);
                assert!(a.cycles < 5000);
                assert!(render(&a).starts_with("WARNING"));
            }
            Err(AnalyzeError::NoCycles { .. }) => {} // the cut fell before the first chunk
            Err(e) => panic!("{e}"),
        }
        std::fs::remove_file(path).unwrap();
    }

    /// An emulator MCAP with `/plant/sync` rows `(plant time, partition)`.
    fn emulator_mcap_of(rows: &[(f64, &'static str)], name: &str) -> Vec<u8> {
        emulator_mcap_from(rows, name, 0)
    }

    /// [`emulator_mcap_of`] with its log times from `from_ns` on.
    pub(crate) fn emulator_mcap_from(
        rows: &[(f64, &'static str)],
        name: &str,
        from_ns: u64,
    ) -> Vec<u8> {
        use hil_log::{Channel, LogRecord, McapLog};
        struct Row(f64, &'static str, u64);
        impl LogRecord for Row {
            fn channel(&self) -> usize {
                0
            }
            fn log_time_ns(&self) -> u64 {
                self.2
            }
            fn write_json(&self, out: &mut Vec<u8>) -> serde_json::Result<()> {
                let v = serde_json::json!({"truth": {"t_s": self.0, "partition": self.1}});
                serde_json::to_writer(out, &v)
            }
        }
        let path = std::env::temp_dir().join(format!("analyze-{name}-{}.mcap", std::process::id()));
        let ch = vec![Channel::of::<serde_json::Value>(
            "/plant/sync",
            "hil_can.PlantSample",
        )];
        let mcap = McapLog::<Row>::create(&path, ch, 1 << 16).unwrap();
        let tx = mcap.sender();
        for (k, &(t, p)) in rows.iter().enumerate() {
            tx.log(Row(t, p, from_ns + k as u64 * 1_000_000));
        }
        drop(tx);
        mcap.finish().unwrap();
        let bytes = std::fs::read(&path).unwrap();
        std::fs::remove_file(&path).unwrap();
        bytes
    }

    /// A daemon MCAP of `n` cycles `every_s` apart (logged at their times), the motor at
    /// rest on its 1 rad target.
    pub(crate) fn at_rest_on_target(n: usize, every_s: f64, name: &str) -> Vec<u8> {
        at_rest_on_target_from(n, every_s, name, 0)
    }

    /// [`at_rest_on_target`], logged from `from_ns` on.
    fn at_rest_on_target_from(n: usize, every_s: f64, name: &str, from_ns: u64) -> Vec<u8> {
        let samples: Vec<Sample> = (0..n)
            .map(|k| Sample {
                t_s: k as f64 * every_s,
                reference_rad: 1.0,
                q_m: 1.0,
                qdot_m: 0.0,
                torque_nm: 0.0,
                saturated: false,
            })
            .collect();
        let (path, bytes) = mcap_from(&samples, name, from_ns);
        std::fs::remove_file(&path).unwrap();
        bytes
    }

    #[test]
    fn partition_time_is_plant_time_even_when_cycles_were_skipped() {
        // The daemon logged every third slot (a late host skips periods); the drive,
        // clocked by SYNC, sampled the plant every 1 ms of its own time: 0.3 s in BM-high,
        // then 0.7 s in CM-low. The daemon's sample spacing (3 ms) must not scale it.
        let bytes = at_rest_on_target(334, 0.003, "skipped");
        let rows: Vec<(f64, &'static str)> = (0..1000)
            .map(|k| (k as f64 * 0.001, if k < 300 { "BM-high" } else { "CM-low" }))
            .collect();
        let emu = emulator_mcap_of(&rows, "skipped-emu");
        let a = analyze(
            ("run.mcap", &read("run.mcap", &bytes).unwrap()),
            Some(("emu.mcap", &read("emu.mcap", &emu).unwrap())),
            Options::default(),
        )
        .unwrap();
        let p = a.partitions.unwrap();
        assert!((p["BM-high"].seconds - 0.300).abs() < 1e-9, "{p:?}");
        assert!((p["CM-low"].seconds - 0.700).abs() < 1e-9, "{p:?}");
        assert!((p["BM-high"].fraction + p["CM-low"].fraction - 1.0).abs() < 1e-12);
        assert_eq!(p["BM-low"].seconds, 0.0);
    }

    /// An emulator log that holds more than the run (another run before it, as a
    /// standalone emulator's does, and the safe stop's SYNCs after it): the time per
    /// partition is the run's own.
    #[test]
    fn partition_time_is_the_runs_own() {
        let run = read(
            "run.mcap",
            // Each cycle logged when its command went out, 0.4 ms after its SYNC.
            &at_rest_on_target_from(1000, 0.001, "own", 500_400_000),
        )
        .unwrap();
        // 0.5 s of another run in CM-high before, the run's 1 s (0.3 s BM-high, 0.7 s
        // CM-low), then 0.2 s of safe stop in BM-low.
        let rows: Vec<(f64, &'static str)> = (0..1700)
            .map(|k| {
                let p = match k {
                    0..500 => "CM-high",
                    500..800 => "BM-high",
                    800..1500 => "CM-low",
                    _ => "BM-low",
                };
                (k as f64 * 0.001, p)
            })
            .collect();
        let emu = read("emu.mcap", &emulator_mcap_from(&rows, "own-emu", 0)).unwrap();
        let a = analyze(
            ("run.mcap", &run),
            Some(("emu.mcap", &emu)),
            Options::default(),
        )
        .unwrap();
        assert!(!render(&a).contains("covers"), "{}", render(&a));
        let p = a.partitions.unwrap();
        assert!((p["BM-high"].seconds - 0.300).abs() < 1e-9, "{p:?}");
        assert!((p["CM-low"].seconds - 0.700).abs() < 1e-9, "{p:?}");
        assert_eq!(
            (p["CM-high"].seconds, p["BM-low"].seconds),
            (0.0, 0.0),
            "{p:?}"
        );
        // An emulator log cut 0.4 s into the run: its fractions are said to be of that.
        let cut = read("cut.mcap", &emulator_mcap_from(&rows[..900], "own-cut", 0)).unwrap();
        let a = analyze(
            ("run.mcap", &run),
            Some(("cut.mcap", &cut)),
            Options::default(),
        )
        .unwrap();
        let text = render(&a);
        assert!(
            text.contains("(the emulator's log covers 0.400 s of the run's 0.999 s: the fractions are of that)"),
            "{text}"
        );
    }

    #[test]
    fn an_emulator_log_of_another_run_is_refused_naming_both() {
        // Why analyze refused the emulator log `emu` beside `run`.
        let refused = |run: &Recorded, emu: (&str, &Recorded)| match analyze(
            ("run.mcap", run),
            Some(emu),
            Options::default(),
        ) {
            Err(AnalyzeError::NotTheRun(e)) => e,
            other => panic!("{other:?}"),
        };
        // The run's cycles are in its first second; an emulator log of the same length
        // an hour later is another run's, and a wrong time per partition would follow.
        let run = read("run.mcap", &at_rest_on_target(1000, 0.001, "other-run")).unwrap();
        let rows: Vec<(f64, &'static str)> =
            (0..1000).map(|k| (k as f64 * 0.001, "BM-high")).collect();
        let hour = 3_600_000_000_000;
        let later = read("later.mcap", &emulator_mcap_from(&rows, "later", hour)).unwrap();
        let e = refused(&run, ("later.mcap", &later));
        assert!(matches!(e, NotTheRun::OtherRun { .. }), "{e}");
        let text = e.to_string();
        assert!(
            text.starts_with("later.mcap: ")
                && text.contains("run.mcap")
                && text.contains("1970-01-01T01:00:00.000Z"),
            "{text}"
        );
        // A log without SYNC records (the daemon's own, given twice) is no emulator log.
        let e = refused(&run, ("run.mcap", &run));
        assert!(matches!(e, NotTheRun::NoTruth { .. }), "{e}");
        // Its safe stop's SYNCs, a second after the last cycle, are the run's.
        let stop = read(
            "stop.mcap",
            &emulator_mcap_from(&rows, "stop", 1_999_000_000),
        )
        .unwrap();
        assert!(
            analyze(
                ("run.mcap", &run),
                Some(("stop.mcap", &stop)),
                Options::default()
            )
            .is_ok()
        );
        // Where both logs name their run, the names decide: two runs made seconds apart
        // in lockstep overlap in log time, and an hour apart is the same run if they say so.
        let named = |mut r: Recorded, id: &str| {
            r.metadata.push((
                RUN_METADATA.to_owned(),
                BTreeMap::from([(RUN_ID_KEY.to_owned(), id.to_owned())]),
            ));
            r
        };
        let later_bytes = emulator_mcap_from(&rows, "later", hour);
        let (run_a, stop_b) = (named(run, "a"), named(stop, "b"));
        let e = refused(&run_a, ("stop.mcap", &stop_b));
        assert!(matches!(e, NotTheRun::OtherRunId { .. }), "{e}");
        let text = e.to_string();
        assert!(
            text.starts_with("stop.mcap: it is the log of run b, not of the run in run.mcap (a)"),
            "{text}"
        );
        let later_a = named(later, "a");
        analyze(
            ("run.mcap", &run_a),
            Some(("later.mcap", &later_a)),
            Options::default(),
        )
        .unwrap();
        // One name alone (a standalone emulator's log has none): the times decide.
        let later = read("later.mcap", &later_bytes).unwrap();
        let e = refused(&run_a, ("later.mcap", &later));
        assert!(matches!(e, NotTheRun::OtherRun { .. }), "{e}");
    }

    #[test]
    fn not_an_mcap_is_named() {
        let e = read("notes.txt", b"this is not an MCAP file at all").unwrap_err();
        assert!(
            e.to_string().starts_with("notes.txt: not an MCAP file"),
            "{e}"
        );
    }
}
