//! `hil-daemon run`: bring-up on the tokio side, the cycle on its own thread, supervision,
//! the safe stop, the MCAP and the summary. The same path for a real drive (`can0`), the
//! emulator on `vcan0`, and the embedded default (the emulator in-process).

use std::collections::BTreeMap;
use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use can_protocol::bus::{
    AsyncBus, Bus, BusError, CanFilter, InProcBus, SocketCanBus, wire::WireModel,
};
use can_protocol::cia402::State;
use can_protocol::cob::{self, NodeId};
use can_protocol::emcy::{self, Emcy};
use can_protocol::heartbeat::{ConsumerEntry, Heartbeat, HeartbeatConsumer, HeartbeatEvent};
use can_protocol::nmt::{NmtCommand, NmtMessage, NmtState};
use hil_log::{LeadClock, LogClock, LogSummary, McapLog};
use plant_emulator::EmulatorFile;
use plant_emulator::runner::{EmulatorRecord, InProcEmulator};
use serde::Serialize;

use crate::config::{Config, OnLogError, Pace};
use crate::controller::Controller;
use crate::cycle::{self, CycleSetup, CycleSummary, Scaling, Shared, StopCause};
use crate::design::{self, DesignKind, Gains};
use crate::drive_plan::PlanInput;
use crate::log::{self, DaemonRecord, DriveStateRecord};
use crate::master::{self, BringUp, BringUpError, DriveInfo};

/// Command-line overrides of the config.
#[derive(Clone, Debug, Default)]
pub struct Overrides {
    /// `--iface`.
    pub iface: Option<String>,
    /// `--node-id`.
    pub node_id: Option<u8>,
    /// `--duration`.
    pub duration_s: Option<f64>,
    /// `--pace`.
    pub pace: Option<Pace>,
    /// `--mcap`.
    pub mcap: Option<PathBuf>,
    /// `--json`: no status line.
    pub json: bool,
    /// `--overwrite`: an explicit MCAP path that exists may be replaced.
    pub overwrite: bool,
    /// Not a flag: the run's records go to these taps and no MCAP is written (a sweep's
    /// runs that are classified and not kept). The report names the paths the logs would
    /// have had.
    pub taps: Option<crate::analyze::Taps>,
}

/// Why a run could not start or finish.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// A bad override.
    #[error("{0}")]
    Invalid(String),
    /// The bus could not be opened.
    #[error(transparent)]
    Bus(#[from] BusError),
    /// The design failed.
    #[error(transparent)]
    Design(#[from] design::DesignError),
    /// Bring-up failed; the MCAP was finished and holds the frames.
    #[error("bring-up failed: {source} (log: {})", mcap.display())]
    BringUp {
        /// Why.
        #[source]
        source: BringUpError,
        /// The MCAP.
        mcap: PathBuf,
    },
    /// Logging failed.
    #[error(transparent)]
    Log(#[from] hil_log::LogError),
    /// SIGINT or SIGTERM before the bring-up: nothing was sent to the drive, and the
    /// logs, if begun, were finished.
    #[error("stopped by {} before the bring-up: nothing was sent to the drive", .0.name())]
    Interrupted(StopCause),
    /// SIGINT or SIGTERM during the bring-up: it went no further, a drive that had
    /// answered was brought down to a disabled state, and the MCAP was finished.
    #[error("{interrupted} (log: {})", mcap.display())]
    InterruptedBringUp {
        /// Where, and what the drive was left in.
        interrupted: master::Interrupted,
        /// The MCAP.
        mcap: PathBuf,
    },
    /// An OS resource (thread, runtime, signal handler).
    #[error("{what}: {source}")]
    Os {
        /// What.
        what: &'static str,
        /// Why.
        #[source]
        source: std::io::Error,
    },
}

impl RunError {
    /// The signal that stopped the run before its cycle began, if one did.
    pub fn signal(&self) -> Option<StopCause> {
        match self {
            Self::Interrupted(cause) => Some(*cause),
            Self::InterruptedBringUp { interrupted, .. } => Some(interrupted.cause),
            _ => None,
        }
    }

    /// [`Self::signal`], where the run left the drive safe (untouched, or confirmed
    /// disabled): the command then exits with the signal's status.
    pub fn stopped_in_order(&self) -> Option<StopCause> {
        match self {
            Self::InterruptedBringUp { interrupted, .. } if !interrupted.in_order() => None,
            _ => self.signal(),
        }
    }
}

/// The run's result, as `--json` prints it.
#[derive(Clone, Debug, Serialize)]
pub struct RunReport {
    /// Cycles executed.
    pub cycles: u64,
    /// Cycles without feedback.
    pub missed_feedback: u64,
    /// Periods skipped by late cycles.
    pub overruns: u64,
    /// Lockstep: SYNCs sent after their period began, the modeled bus still carrying
    /// earlier frames (the period too short for a cycle's frames at `bus.bitrate`).
    pub late_syncs: u64,
    /// Wrong-length feedback frames rejected.
    pub rejected_frames: u64,
    /// Reference minus position at the end \[rad\].
    pub final_error_rad: f64,
    /// Why the run ended.
    pub stop_cause: StopCause,
    /// The drive confirmed the safe stop.
    pub stop_confirmed: bool,
    /// The drive's last state.
    pub final_state: Option<State>,
    /// Where `final_state` comes from: `tpdo` (the last TPDO1), `sdo` (read at the end
    /// because the PDOs had stopped: a rebooted, stopped or reset drive) or `none`.
    pub final_state_from: &'static str,
    /// Frames a full transmit queue refused (ENOBUFS), dropped rather than sent late.
    pub tx_dropped_frames: u64,
    /// Cycles that lost a frame to a full transmit queue.
    pub tx_queue_full_cycles: u64,
    /// What the interface check found (a real interface: its bit rate, state,
    /// restart-ms; vcan: that the bit rate was not checked); `null` in-process.
    pub interface: Option<can_protocol::bus::interface::InterfaceReport>,
    /// On an interface: frames the daemon's sockets read without the kernel's arrival
    /// stamp and so stamped when read, whose SYNC-to-feedback time is a read time, not an
    /// arrival time. The few that arrive before the kernel's stamping is on, at the start;
    /// a count that grows through the run means the kernel does not stamp this interface's
    /// frames. `null` in-process.
    pub frames_stamped_on_read: Option<u64>,
    /// CAN error frames of the cycle's socket by class (`bus_off`, `error_passive`,
    /// `error_warning`, `no_ack`, `lost_arbitration`, ...).
    pub can_errors: std::collections::BTreeMap<&'static str, u64>,
    /// The highest transmit and receive error counters the controller reported.
    pub error_counters_max: (u8, u8),
    /// Timing statistics \[us\].
    pub timing_us: cycle::TimingSummary,
    /// The gains used.
    pub gains: Gains,
    /// The MCAP file (with `logging.max_file_mb`/`max_file_s`, the base name of its
    /// segments: `mcap_files` lists them).
    pub mcap: PathBuf,
    /// The files the daemon's log was written to, in order (the kept segments).
    pub mcap_files: Vec<PathBuf>,
    /// Messages written to it.
    pub mcap_messages: u64,
    /// Records dropped because the log channel was full.
    pub mcap_dropped: u64,
    /// Records lost because a log had failed (both logs).
    pub mcap_lost: u64,
    /// The embedded emulator's MCAP (plant truth), when the emulator ran in-process.
    pub emulator_mcap: Option<PathBuf>,
    /// The files of the embedded emulator's log, in order.
    pub emulator_mcap_files: Vec<PathBuf>,
    /// The first write error of either log (a full disk, a removed device), naming the
    /// file; `null` when both were written whole.
    pub log_error: Option<String>,
    /// Wall time of the cycle loop, bring-up and safe stop excluded \[s\].
    pub loop_wall_s: f64,
    /// Wall time from the first cycle to both MCAPs written whole, the safe stop and the
    /// writers' backlog included \[s\]: what a run costs whoever waits for its records.
    /// The cycle loop can end with records still queued, so with records this is the
    /// figure a speed is measured by.
    pub logs_finished_wall_s: f64,
    /// Plant time the run covered in virtual time \[s\]: cycles x period, for `asap` and
    /// `lockstep` runs of an emulated drive on its `sync` clock; `null` otherwise (in
    /// realtime, or on a real drive, plant time is the wall's). Over
    /// `logs_finished_wall_s`, the run's speed.
    pub simulated_s: Option<f64>,
    /// CPU time used \[s\].
    pub cpu_s: CpuTimes,
    /// Time a hypervisor took from each CPU during the run, bring-up and stop included
    /// \[ms\] (/proc/stat's steal; zero on bare metal): on a virtual machine, where late
    /// cycles come from.
    pub steal_ms: Vec<f64>,
    /// What the bring-up found and did: identity, device type, supported modes, the
    /// writes, fallbacks and warnings, the scale factors.
    pub drive: DriveInfo,
    /// The process exit code.
    pub exit_code: u8,
}

/// CPU time (user + system) of a run \[s\].
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct CpuTimes {
    /// The cycle thread, from its first cycle to the end of the safe stop.
    pub cycle_thread: f64,
    /// The embedded emulator's thread (none on a real bus).
    pub emulator_thread: Option<f64>,
    /// The whole process, start to end (bring-up, supervision and MCAP writers included).
    pub process: f64,
}

/// The gains a run of `cfg` uses: given, or designed from the weights. Without the design
/// report, which costs as much again (a sweep's map asks this for every point of its grid).
pub fn gains_of(cfg: &Config) -> Result<Gains, design::DesignError> {
    match cfg.controller.gains {
        Some(g) => Ok(g),
        None => Ok(designed(cfg)?.gains),
    }
}

/// The design from `cfg`'s weights, on its partition (contact, low speed by default).
fn designed(cfg: &Config) -> Result<design::Design, design::DesignError> {
    let period = cfg.cycle.period_s();
    let p = cfg
        .controller
        .design
        .unwrap_or(plant_emulator::Partition::ContactLow);
    let w = cfg.controller.weights();
    let d = if cfg.controller.discrete {
        design::design_discrete(&cfg.plant, p, &w, period)?
    } else {
        design::design_continuous(&cfg.plant, p, &w, period)?
    };
    debug_assert!(d.kind == DesignKind::Discrete || !cfg.controller.discrete);
    Ok(d)
}

/// The gains a run of `cfg` uses (as [`gains_of`]) and the design report for them (the run
/// report's `design`).
pub fn gains_and_report(cfg: &Config) -> Result<(Gains, serde_json::Value), design::DesignError> {
    if let Some(g) = cfg.controller.gains {
        let report = design::report_gains(&cfg.plant, &g, cfg.cycle.period_s());
        return Ok((g, serde_json::to_value(report).unwrap_or_default()));
    }
    let d = designed(cfg)?;
    Ok((
        d.gains,
        serde_json::to_value(design::report(&cfg.plant, &d)).unwrap_or_default(),
    ))
}

/// A log's sender for this pace. Records are dropped when the writer falls behind in real
/// time (a cycle must not wait for a disk), never in virtual time (`asap`, `lockstep`):
/// there the loop outruns the writer and waits for it, which costs only wall time. Every
/// producer waits, not only the cycle thread: one that keeps the channel full leaves the
/// others (the tokio side, log lines) no room (a loaded 60 s lockstep run lost one record
/// so). In `asap` a wait is at most the writer's batch interval (10 ms), well inside the
/// pace's feedback window (100 periods) and the emulated drive's SYNC window.
fn sender_for<R: hil_log::LogRecord>(
    pace: Pace,
    s: hil_log::LogSender<R>,
) -> hil_log::LogSender<R> {
    if pace != Pace::Realtime {
        s.lossless()
    } else {
        s
    }
}

/// How long each side of the embedded bus spins for the other's frame in `asap` pace.
const ASAP_IDLE_SPIN: Duration = Duration::from_micros(50);

/// `run.mcap` -> `run-emulator.mcap`.
pub fn emulator_mcap_path(mcap: &Path) -> PathBuf {
    let stem = mcap
        .file_stem()
        .map_or_else(|| "run".into(), |s| s.to_string_lossy().into_owned());
    mcap.with_file_name(format!("{stem}-emulator.mcap"))
}

/// The first file of the run logging to `mcap` that exists already: the daemon's or the
/// embedded emulator's, whole or as segments.
fn log_files_taken(mcap: &Path) -> Option<PathBuf> {
    hil_log::existing_file(mcap).or_else(|| hil_log::existing_file(&emulator_mcap_path(mcap)))
}

/// `runs/<config name>-<UTC start time>.mcap` (e.g. `runs/paper-exp2-20261215T143313Z.mcap`),
/// with `-2`, `-3`, ... when a run of the same second has it already: no run replaces
/// another's log.
fn default_mcap(config_path: &Path, started: std::time::SystemTime) -> PathBuf {
    let stem = config_path
        .file_stem()
        .map_or_else(|| "run".into(), |s| s.to_string_lossy().into_owned());
    let stamp: String = humantime::format_rfc3339_seconds(started)
        .to_string()
        .chars()
        .filter(|c| !matches!(c, '-' | ':'))
        .collect();
    let dir = PathBuf::from("runs");
    let mut n = 1;
    loop {
        let name = if n == 1 {
            format!("{stem}-{stamp}.mcap")
        } else {
            format!("{stem}-{stamp}-{n}.mcap")
        };
        let p = dir.join(name);
        if log_files_taken(&p).is_none() {
            return p;
        }
        n += 1;
    }
}

/// Two endpoints on the drive's bus: one for the tokio side, one for the cycle thread.
pub struct Endpoints {
    /// Bring-up and supervision.
    pub tokio_side: Box<dyn Bus>,
    /// The cycle thread.
    pub cycle_side: Box<dyn Bus>,
}

/// A supervisor poll (every 5 ms) later than this after the one before is the host holding
/// the process still, not a late scheduler: the drive's heartbeat watch starts again.
const SUPERVISOR_HELD_STILL: Duration = Duration::from_millis(100);

/// This run's identity, in the `run` metadata of both its MCAPs (the embedded drive's too),
/// so that `analyze` and `export` tell an emulator log of this run from another's where
/// their log times cannot (two lockstep runs made a second apart span the same minute):
/// the Unix time of the start, the process, and how many runs the process made before (a
/// sweep's).
fn new_run_id() -> String {
    static RUNS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let unix_ns = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos());
    let n = RUNS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    format!("{unix_ns}-{}-{n}", std::process::id())
}

fn run_metadata(id: &str) -> BTreeMap<String, String> {
    BTreeMap::from([(crate::analyze::RUN_ID_KEY.to_owned(), id.to_owned())])
}

/// Runs the daemon: returns the report (the exit code is in it), or an error before the
/// cycle could start.
pub fn run(
    cfg: &Config,
    config_path: &Path,
    config_text: &str,
    o: &Overrides,
) -> Result<RunReport, RunError> {
    run_with(cfg, config_path, config_text, o, None)
}

/// [`run`] on endpoints the caller opened (tests put fault injection between daemon and
/// drive this way); `None` opens them from the config as `run` does.
pub fn run_with(
    cfg: &Config,
    config_path: &Path,
    config_text: &str,
    o: &Overrides,
    endpoints: Option<Endpoints>,
) -> Result<RunReport, RunError> {
    let steal_before = crate::rt_check::steal_now();
    let mut cfg = cfg.clone();
    if let Some(n) = o.node_id {
        NodeId::new(n).map_err(|e| RunError::Invalid(format!("--node-id: {e}")))?;
        cfg.drive.node_id = n;
    }
    if let Some(d) = o.duration_s {
        if d.is_nan() || d <= 0.0 {
            return Err(RunError::Invalid(format!(
                "--duration {d}: must be a positive number of seconds, or inf"
            )));
        }
        cfg.run.duration_s = d;
    }
    if let Some(p) = o.pace {
        cfg.cycle.pace = p;
    }
    if o.iface.is_some() {
        cfg.bus.iface = o.iface.clone();
    }
    cfg.validate().map_err(RunError::Invalid)?;
    let rotation = cfg.logging.rotation().map_err(RunError::Invalid)?;
    if let Some(cause) = signalled() {
        // Before any log is begun or the bus opened.
        return Err(RunError::Interrupted(cause));
    }
    let run_id = new_run_id();
    if let Some(c) = cfg.cycle.cpu {
        // The thread plan: everything started from here (tokio, the MCAP writers) stays
        // off the cycle thread's core; the cycle thread and the drive thread pin
        // themselves.
        cycle::keep_off_cpu(c);
    }
    // Held to the end of the run (dropped with this function's locals).
    let _cpu_latency = cfg
        .cycle
        .cpu_dma_latency_us
        .and_then(cycle::hold_cpu_latency);
    if cfg.run.duration_s.is_infinite() && !rotation.splits() {
        tracing::warn!(
            "an open-ended run logs into one growing file: set logging.max_file_mb or logging.max_file_s to rotate it"
        );
    }
    let node = NodeId::new(cfg.drive.node_id).map_err(|e| RunError::Invalid(e.to_string()))?;
    let master_node =
        NodeId::new(cfg.bus.master_node_id).map_err(|e| RunError::Invalid(e.to_string()))?;
    let (gains, design_json) = gains_and_report(&cfg)?;

    let explicit = o.mcap.clone().or_else(|| cfg.logging.mcap.clone());
    let mcap_path = match &explicit {
        Some(p) => {
            // A path given is used as given, but never over another run's log by accident.
            let taken = log_files_taken(p);
            if let Some(f) = taken
                && !o.overwrite
            {
                return Err(RunError::Invalid(format!(
                    "{} exists (another run's log?): pass --overwrite to replace it, or give another --mcap",
                    f.display()
                )));
            }
            p.clone()
        }
        None => default_mcap(config_path, std::time::SystemTime::now()),
    };
    // The drive outlives the run, and another master can share its bus, unless it is the
    // embedded drive on its own bus.
    let shared_bus = endpoints.is_some() || cfg.bus.iface.is_some();
    if !shared_bus && !cfg.cycle.sync_producer {
        return Err(RunError::Invalid(
            "cycle.sync_producer = false follows another SYNC producer on an interface; the embedded emulated drive's bus has none: give --iface (bus.iface), or set cycle.sync_producer = true".into(),
        ));
    }
    // The bus first: a bad interface leaves no output behind.
    let mut embedded = None;
    let mut emulator_log = None;
    let mut lockstep_bus = None;
    let mut interface = None;
    let mut stamped_on_read = None;
    let (tokio_side, cycle_side): (Box<dyn Bus>, Box<dyn Bus>) = match (endpoints, &cfg.bus.iface) {
        (Some(_), _) if cfg.cycle.pace == Pace::Lockstep => {
            return Err(RunError::Invalid(
                "cycle.pace = \"lockstep\" runs the embedded emulated drive only".into(),
            ));
        }
        (Some(e), _) => (e.tokio_side, e.cycle_side),
        (None, Some(iface)) => {
            // The interface before anything else: there, up, at the config's bit rate.
            let report = can_protocol::bus::interface::check(iface, cfg.bus.bitrate)
                .map_err(|e| RunError::Invalid(e.to_string()))?;
            for n in &report.notes {
                tracing::info!("{iface}: {n}");
            }
            if let Some(state) = report.state
                && state != "error_active"
            {
                tracing::warn!("{iface}: the controller is {state} before the run");
            }
            interface = Some(report);
            let b = SocketCanBus::open(iface)?;
            stamped_on_read = Some(b.stamped_on_read());
            let sibling = b.open_sibling()?;
            (Box::new(b), sibling)
        }
        (None, None) => {
            let bus = if cfg.bus.wire_model {
                InProcBus::with_wire_model(
                    "in-process",
                    WireModel {
                        bitrate: cfg.bus.bitrate,
                        ..WireModel::one_megabit()
                    },
                )
            } else {
                InProcBus::new("in-process")
            };
            // Flat out, both sides spin briefly for the other's frames instead of paying a
            // wake-up per frame (BENCHMARKS.md); paced runs block and stay cheap.
            if cfg.cycle.pace != Pace::Realtime {
                bus.set_idle_spin(ASAP_IDLE_SPIN);
            }
            let a = bus.endpoint();
            let c = bus.endpoint();
            let file = emulator_file(&cfg, rotation);
            // The embedded emulator logs its truth beside the daemon's MCAP.
            let sender = if cfg.logging.cycle_records {
                let path = emulator_mcap_path(&mcap_path);
                let log = match &o.taps {
                    Some(taps) => McapLog::tap(&path, 1 << 16, taps.emulator())?,
                    None => McapLog::<EmulatorRecord>::create_with(
                        &path,
                        plant_emulator::runner::channels(),
                        1 << 16,
                        rotation,
                        cfg.logging.compression,
                    )?,
                };
                // What it ran, so the file (each segment) stands on its own.
                log.metadata(
                    "config",
                    BTreeMap::from([
                        ("path".to_owned(), config_path.display().to_string()),
                        ("toml".to_owned(), config_text.to_owned()),
                    ]),
                );
                log.metadata(crate::analyze::RUN_METADATA, run_metadata(&run_id));
                let sender = plant_emulator::runner::keeping(
                    sender_for(cfg.cycle.pace, log.sender()),
                    file.log_frames,
                    file.log_plant_events,
                );
                emulator_log = Some(log);
                Some(sender)
            } else {
                None
            };
            // The drive stands for hardware with its own processor, and the cycle waits on
            // it: just below the cycle thread.
            let (priority, cpu) = (
                cfg.cycle.priority.map(|p| (p - 1).max(1)),
                cfg.cycle.drive_cpu,
            );
            embedded = Some(
                InProcEmulator::spawn_with(&bus, &file, sender, move || {
                    cycle::thread_plan("embedded drive thread", priority, cpu);
                })
                .map_err(|source| RunError::Os {
                    what: "starting the embedded emulator",
                    source,
                })?,
            );
            if cfg.cycle.pace == Pace::Lockstep {
                lockstep_bus = Some(bus.clone());
            }
            (Box::new(a), Box::new(c))
        }
    };
    let mcap = match &o.taps {
        Some(taps) => McapLog::tap(&mcap_path, cfg.logging.channel_capacity, taps.daemon())?,
        None => McapLog::<DaemonRecord>::create_with(
            &mcap_path,
            log::channels(),
            cfg.logging.channel_capacity,
            rotation,
            cfg.logging.compression,
        )?,
    };
    let mut healths = vec![mcap.health()];
    healths.extend(emulator_log.as_ref().map(McapLog::health));
    mcap.metadata(crate::analyze::RUN_METADATA, run_metadata(&run_id));
    mcap.metadata(
        "config",
        BTreeMap::from([
            ("path".to_owned(), config_path.display().to_string()),
            ("toml".to_owned(), config_text.to_owned()),
        ]),
    );
    mcap.metadata(
        "design",
        BTreeMap::from([("report".to_owned(), design_json.to_string())]),
    );
    mcap.metadata(
        "versions",
        BTreeMap::from([
            (
                "hil-daemon".to_owned(),
                env!("CARGO_PKG_VERSION").to_owned(),
            ),
            (
                "bus".to_owned(),
                cfg.bus
                    .iface
                    .clone()
                    .unwrap_or_else(|| "in-process (embedded emulator)".into()),
            ),
        ]),
    );
    let clock = LogClock::new();
    // Wall-clock records (log lines, the tokio side's) move with a lockstep run's timeline.
    let wall_clock = LeadClock::new(clock, hil_log::Lead::default());
    log::set_sink(Some((
        sender_for(cfg.cycle.pace, mcap.sender()),
        wall_clock.clone(),
    )));
    let mut emulator_cpu = None;
    let side = match (lockstep_bus, embedded.take()) {
        (Some(bus), Some(emulator)) => CycleSide::Lockstep {
            bus,
            emulator,
            heard: cycle_side,
            wire: WireModel {
                bitrate: cfg.bus.bitrate,
                ..WireModel::one_megabit()
            },
            cpu: &mut emulator_cpu,
        },
        (_, e) => {
            embedded = e;
            CycleSide::Bus(cycle_side)
        }
    };
    let result = supervise(
        &cfg,
        node,
        master_node,
        gains,
        tokio_side,
        side,
        &mcap,
        &healths,
        clock,
        wall_clock,
        o.json,
        shared_bus,
    );
    log::set_sink(None);
    if let Some(e) = embedded {
        emulator_cpu = e.stop_timed().ok().map(|(_, cpu)| cpu);
    }
    let (emulator_mcap, emulator_summary) = match emulator_log {
        Some(log) => {
            let path = log.path().to_owned();
            (Some(path), Some(log.finish()?))
        }
        None => (None, None),
    };
    if let Ok((summary, _)) = &result {
        // How the run ended, for `analyze` (and its classification) to read back.
        mcap.metadata(
            "stop",
            BTreeMap::from([
                ("cause".to_owned(), summary.stop_cause.name().to_owned()),
                ("confirmed".to_owned(), summary.stop_confirmed.to_string()),
            ]),
        );
    }
    let summary_log: LogSummary = mcap.finish()?;
    let logs_finished = Instant::now();
    let log_error = summary_log
        .error
        .clone()
        .or_else(|| emulator_summary.as_ref().and_then(|s| s.error.clone()));
    if let Some(e) = &log_error {
        tracing::error!("{e}: the log holds what was written before it");
    }
    match result {
        Ok((summary, drive)) => {
            // An unconfirmed stop is a failure whatever the cause.
            let exit_code = if summary.stop_confirmed {
                summary.stop_cause.exit_code()
            } else {
                1
            };
            Ok(RunReport {
                cycles: summary.cycles,
                missed_feedback: summary.missed_feedback,
                overruns: summary.overruns,
                late_syncs: summary.late_syncs,
                rejected_frames: summary.rejected_frames,
                final_error_rad: summary.final_error_rad,
                stop_cause: summary.stop_cause,
                stop_confirmed: summary.stop_confirmed,
                final_state: summary.final_state,
                final_state_from: summary.final_state_from,
                tx_dropped_frames: summary.tx_dropped_frames,
                tx_queue_full_cycles: summary.tx_queue_full_cycles,
                can_errors: summary.can_errors.clone(),
                interface,
                frames_stamped_on_read: stamped_on_read.as_ref().map(|c| c.get()),
                error_counters_max: summary.error_counters_max,
                timing_us: summary.timing_us,
                gains,
                mcap: mcap_path,
                mcap_files: summary_log.files,
                mcap_messages: summary_log.messages,
                mcap_dropped: summary_log.dropped,
                mcap_lost: summary_log.lost + emulator_summary.as_ref().map_or(0, |s| s.lost),
                emulator_mcap,
                emulator_mcap_files: emulator_summary.map(|s| s.files).unwrap_or_default(),
                log_error,
                loop_wall_s: summary.loop_wall_s,
                logs_finished_wall_s: logs_finished
                    .saturating_duration_since(summary.loop_started)
                    .as_secs_f64(),
                simulated_s: (cfg.cycle.pace != Pace::Realtime
                    && cfg.bus.iface.is_none()
                    && cfg.emulator.virtual_time())
                .then(|| summary.cycles as f64 * cfg.cycle.period_s()),
                cpu_s: CpuTimes {
                    cycle_thread: summary.cycle_cpu_s,
                    emulator_thread: emulator_cpu,
                    process: hil_log::process::process_cpu_s(),
                },
                steal_ms: crate::rt_check::steal_ms_since(&steal_before),
                drive,
                exit_code,
            })
        }
        Err(Supervise::BringUp(BringUpError::Interrupted(interrupted))) => {
            Err(RunError::InterruptedBringUp {
                interrupted,
                mcap: mcap_path,
            })
        }
        Err(Supervise::BringUp(source)) => Err(RunError::BringUp {
            source,
            mcap: mcap_path,
        }),
        Err(Supervise::Interrupted(cause)) => Err(RunError::Interrupted(cause)),
        Err(Supervise::Os(what, source)) => Err(RunError::Os { what, source }),
    }
}

/// The cycle thread's side of the bus: its endpoint, or in lockstep the embedded drive,
/// taken over from its thread once bring-up is done.
enum CycleSide<'a> {
    Bus(Box<dyn Bus>),
    Lockstep {
        bus: InProcBus,
        emulator: InProcEmulator,
        /// The cycle's endpoint during the bring-up: what it heard goes into the log.
        heard: Box<dyn Bus>,
        wire: WireModel,
        /// The emulator thread's CPU time, up to the hand-over \[s\].
        cpu: &'a mut Option<f64>,
    },
}

enum Supervise {
    BringUp(BringUpError),
    Interrupted(StopCause),
    Os(&'static str, std::io::Error),
}

/// How long a bring-up on a shared bus listens, at least, for another master (its SYNC,
/// RPDOs or SDO requests to the drive, a heartbeat of the daemon's node-ID:
/// `master::Heard`) before it sends anything to the drive (five periods, if longer): many
/// of another daemon's periods, at least two of the frames of a PLC or vendor tool that
/// commands or polls the drive every 100 ms, and the four SYNCs a follower must hear
/// (`master::SYNCS_TO_FOLLOW`). A slower SYNC is caught once the run produces its own
/// (three foreign SYNCs stop it).
pub const LISTEN: Duration = Duration::from_millis(250);

/// SIGINT and SIGTERM, seen as flags from when the command began ([`watch_signals`]).
static SIGNALS: std::sync::OnceLock<[Arc<std::sync::atomic::AtomicBool>; 2]> =
    std::sync::OnceLock::new();

/// Takes SIGINT and SIGTERM from now on, as flags [`signalled`] reads: a Ctrl-C while the
/// config is read and the gains designed, or between a sweep's runs, is not lost (the
/// default action would end the process with its logs unfinished), and a run whose
/// supervisor begins after it stops before its bring-up. A run's supervisor also takes
/// them itself, for its safe stop.
pub fn watch_signals() -> std::io::Result<()> {
    let flags = [0, 1].map(|_| Arc::new(std::sync::atomic::AtomicBool::new(false)));
    for (sig, flag) in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM]
        .into_iter()
        .zip(&flags)
    {
        signal_hook::flag::register(sig, Arc::clone(flag))?;
    }
    let _ = SIGNALS.set(flags);
    Ok(())
}

/// SIGINT (first) or SIGTERM, if either came since [`watch_signals`].
pub fn signalled() -> Option<StopCause> {
    let [int, term] = SIGNALS.get()?;
    let seen = |f: &std::sync::atomic::AtomicBool| f.load(std::sync::atomic::Ordering::Relaxed);
    if seen(int) {
        Some(StopCause::Sigint)
    } else {
        seen(term).then_some(StopCause::Sigterm)
    }
}

/// The embedded emulated drive's file, from the daemon's config: its plant, drive,
/// integrator, period, what it logs (`rotation`: the config's, checked), and whether the
/// master paces by virtual time.
pub fn emulator_file(cfg: &Config, rotation: hil_log::Rotation) -> EmulatorFile {
    EmulatorFile {
        plant: cfg.plant,
        drive: cfg.drive,
        emulator: cfg.emulator.clone(),
        period_us: cfg.cycle.period_us,
        log_frames: cfg.logging.frames,
        log_plant_events: cfg.logging.plant_events,
        log_rotation: rotation,
        log_compression: cfg.logging.compression,
        virtual_pace: cfg.cycle.pace != Pace::Realtime,
    }
}

/// What the config asks of the bring-up.
pub fn plan_input(cfg: &Config, node: NodeId, master: NodeId) -> PlanInput<'_> {
    PlanInput {
        node,
        master,
        drive: &cfg.drive,
        drive_keys: &cfg.drive_keys,
        period_us: cfg.cycle.period_us,
        sync_producer: cfg.cycle.sync_producer,
        drive_heartbeat_ms: cfg.limits.drive_heartbeat_ms,
        master_heartbeat_ms: cfg.limits.master_heartbeat_ms,
    }
}

#[allow(clippy::too_many_arguments)]
fn supervise(
    cfg: &Config,
    node: NodeId,
    master_node: NodeId,
    gains: Gains,
    tokio_side: Box<dyn Bus>,
    cycle_side: CycleSide<'_>,
    mcap: &McapLog<DaemonRecord>,
    logs: &[hil_log::LogHealth],
    clock: LogClock,
    wall_clock: LeadClock,
    json: bool,
    shared_bus: bool,
) -> Result<(CycleSummary, DriveInfo), Supervise> {
    // The tokio side stamps by the wall clock (`wall_clock`); the cycle thread by its bus's
    // (`clock`), and sets the lead that moves the other on.
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| Supervise::Os("tokio runtime", e))?;
    rt.block_on(async move {
        // Signals first: a Ctrl-C at any point, even during bring-up, ends in the safe stop.
        let mut sigint = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::interrupt()).map_err(|e| Supervise::Os("SIGINT handler", e))?;
        let mut sigterm = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).map_err(|e| Supervise::Os("SIGTERM handler", e))?;
        // One that came before these listened: no bring-up.
        if let Some(cause) = signalled() {
            return Err(Supervise::Interrupted(cause));
        }
        let mut bus = AsyncBus::new(tokio_side).map_err(|e| Supervise::Os("async bus", std::io::Error::other(e.to_string())))?;
        let raw = Arc::clone(bus.bus());
        // The daemon's own heartbeat, from when the bring-up has heard no other master and
        // before it configures the drive, so the drive's consumer is armed.
        let hb_bus = Arc::clone(&raw);
        let hb_period = Duration::from_millis(cfg.limits.master_heartbeat_ms.into());
        let on_air = Arc::new(tokio::sync::Notify::new());
        let hb_on_air = Arc::clone(&on_air);
        let heartbeat = tokio::spawn(async move {
            hb_on_air.notified().await;
            let mut tick = tokio::time::interval(hb_period);
            loop {
                tick.tick().await;
                let _ = hb_bus.write_frame(&Heartbeat { node: master_node, state: NmtState::Operational }.encode());
            }
        });
        let l = &cfg.limits;
        let bring = BringUp {
            input: plan_input(cfg, node, master_node),
            timeout: Duration::from_millis(l.bringup_timeout_ms.into()),
            mode_timeout: Duration::from_millis(l.mode_switch_timeout_ms.into()),
            sdo_timeout: Duration::from_millis(l.sdo_timeout_ms.into()),
            sdo_retries: l.sdo_retries,
            stop_timeout: Duration::from_millis(l.stop_timeout_ms.into()),
            listen: shared_bus
                .then(|| LISTEN.max(Duration::from_micros(cfg.cycle.period_us.into()) * 5)),
            realtime: cfg.cycle.pace == Pace::Realtime,
            on_air: Some(on_air),
        };
        // A signal from here on asks the run to stop: the bring-up asks before each step,
        // the cycle at each period.
        let shared = Arc::new(Shared::with_lead(wall_clock.lead().clone()));
        let signals = {
            let shared = Arc::clone(&shared);
            tokio::spawn(async move {
                loop {
                    tokio::select! {
                        _ = sigint.recv() => shared.request_stop(StopCause::Sigint),
                        _ = sigterm.recv() => shared.request_stop(StopCause::Sigterm),
                    }
                }
            })
        };
        tracing::info!("bring-up of node {node} on {}", raw.name());
        let stop = || shared.requested();
        let mut info: DriveInfo = match master::bring_up_until(&mut bus, &bring, &stop).await {
            Ok(i) => i,
            Err(e) => {
                heartbeat.abort();
                signals.abort();
                // What the cycle's endpoint heard of the bring-up goes into the log, as
                // the first cycle would have logged it: for a drive that refused it, the
                // SDO exchange up to the refusal.
                if cfg.logging.cycle_records {
                    let heard = match cycle_side {
                        CycleSide::Bus(b) => b,
                        CycleSide::Lockstep { heard, .. } => heard,
                    };
                    let sender = sender_for(cfg.cycle.pace, mcap.sender()).frames(cfg.logging.frames);
                    let heard = log::LoggedBus::new(heard, sender, clock);
                    can_protocol::bus::queued(&heard).take(cycle::HEARD_AT_MOST).for_each(drop);
                }
                return Err(Supervise::BringUp(e));
            }
        };
        let sc = info.plan.scaling.clone();
        tracing::info!(
            "drive enabled in CST: rated torque {} mNm, max torque {} per mille, velocity {}{}, {} writes, {} fallbacks",
            sc.rated_torque_mnm, sc.max_torque_permille, sc.velocity_unit,
            if sc.velocity_from_position { " (controller: position differences)" } else { "" },
            info.plan.writes.len(), info.plan.fallbacks.len()
        );
        let rated_nm = f64::from(sc.rated_torque_mnm) / 1000.0;
        let drive_max_nm = rated_nm * f64::from(sc.max_torque_permille) / 1000.0;
        let setup = CycleSetup {
            node,
            period: Duration::from_micros(cfg.cycle.period_us.into()),
            pace: cfg.cycle.pace,
            feedback_timeout: Duration::from_micros(u64::from(cfg.cycle.feedback_timeout_us.unwrap_or(match cfg.cycle.pace {
                Pace::Realtime => cfg.cycle.period_us * 4 / 5,
                // Short enough that a few missed cycles stay inside a drive's SYNC-loss
                // window. A real drive's window is a few periods: asap is for emulated
                // drives, whose configs widen it (configs/paper-*.toml: 500).
                Pace::Asap | Pace::Lockstep => cfg.cycle.period_us * 100,
            }))),
            sync_producer: cfg.cycle.sync_producer,
            duration_s: cfg.run.duration_s,
            max_missed: l.max_missed_feedback,
            max_tx_queue_full: l.max_tx_queue_full,
            stop_on_error_passive: cfg.bus.stop_on_error_passive,
            max_position_rad: l.max_position_rad,
            max_velocity_rad_per_s: l.max_velocity_rad_per_s,
            stop_timeout: Duration::from_millis(l.stop_timeout_ms.into()),
            scaling: Scaling {
                rad_per_count: cfg.drive.rad_per_count(),
                velocity_units_per_rad_s: sc.velocity_units_per_rad_s,
                velocity_from_position: sc.velocity_from_position,
                rated_torque_nm: rated_nm,
                max_torque_permille: sc.max_torque_permille,
            },
            reference: cfg.reference.clone(),
            priority: cfg.cycle.priority,
            lock_memory: cfg.cycle.lock_memory,
            cpu: cfg.cycle.cpu,
        };
        let cycle_side: Box<dyn Bus> = match cycle_side {
            CycleSide::Bus(b) => b,
            CycleSide::Lockstep { bus, emulator, heard, wire, cpu } => {
                let master = plant_emulator::lockstep::MasterHeartbeat {
                    node: master_node,
                    period: Duration::from_millis(l.master_heartbeat_ms.into()),
                };
                let (drive, thread_cpu) = emulator
                    .into_lockstep(&bus, master, wire)
                    .map_err(|e| Supervise::Os("lockstep hand-over", std::io::Error::other(e.to_string())))?;
                *cpu = Some(thread_cpu);
                drive.heard_before(can_protocol::bus::queued(heard.as_ref()));
                tracing::info!("lockstep: the drive runs on the cycle thread from here");
                Box::new(drive)
            }
        };
        let controller = Controller::new(gains, l.torque_limit_nm.unwrap_or(drive_max_nm).min(drive_max_nm));
        let (done_tx, mut done_rx) = tokio::sync::oneshot::channel();
        let thread_shared = Arc::clone(&shared);
        let sender = sender_for(cfg.cycle.pace, mcap.sender()).frames(cfg.logging.frames);
        let final_sender = sender.clone();
        let records = cfg.logging.cycle_records;
        let cycle_thread = std::thread::Builder::new()
            .name("hil-cycle".into())
            .spawn(move || {
                let log = records.then_some(&sender);
                let s = cycle::run(cycle_side.as_ref(), &setup, controller, &thread_shared, log, clock);
                let _ = done_tx.send(());
                // Handed back: a lockstep drive is reachable only through it.
                (s, cycle_side)
            })
            .map_err(|e| Supervise::Os("cycle thread", e))?;
        // Supervision until the cycle thread has finished its safe stop.
        let mut consumer = HeartbeatConsumer::new();
        // Not in lockstep: the drive is on the cycle thread and beats in its virtual time,
        // which a stall of the host (steal, a debugger, a loaded machine) holds still while
        // the wall clock runs on; by the wall clock its beats would look lost.
        if info.plan.drive_heartbeat && cfg.cycle.pace != Pace::Lockstep {
            consumer.watch(ConsumerEntry { node, timeout: Duration::from_millis(u64::from(l.drive_heartbeat_ms) * 3) });
        }
        let mut poll = tokio::time::interval(Duration::from_millis(5));
        let mut last_poll = Instant::now();
        let mut status = tokio::time::interval(Duration::from_millis(200));
        let tty = !json && std::io::stdout().is_terminal();
        let started = Instant::now();
        let log_sender = sender_for(cfg.cycle.pace, mcap.sender());
        // An EMCY from the drive: said and logged, with the time it arrived; true if it is one.
        let log_emcy = |rx: &can_protocol::bus::Received| {
            let Ok(e) = Emcy::decode(&rx.frame) else { return false };
            if e.node != node || e.error_code == emcy::code::NO_ERROR {
                return false;
            }
            tracing::error!("EMCY from node {node}: {}", emcy::explain(&e, info.identity[0]));
            log_sender.log(DaemonRecord::Drive(DriveStateRecord::Emcy { code: e.error_code, register: e.error_register, meaning: emcy::describe(e.error_code) }, wall_clock.ns(rx.timestamp)));
            true
        };
        let mut log_failure_seen = false;
        loop {
            tokio::select! {
                _ = &mut done_rx => break,
                r = bus.read_frame() => match r {
                    Ok(rx) => {
                        let now = Instant::now();
                        let f = &rx.frame;
                        let _ = consumer.on_frame(f, now);
                        let running = !shared.stopping();
                        // The drive rebooted: its boot-up message, or its heartbeat no
                        // longer operational (with or without a consumer configured).
                        if let Ok(hb) = Heartbeat::decode(f) && hb.node == node && running {
                            if hb.is_boot_up() {
                                tracing::error!("node {node} sent its boot-up message mid-run: the drive rebooted");
                                shared.request_stop(StopCause::DriveRebooted);
                            } else if hb.state != NmtState::Operational {
                                tracing::error!("node {node}'s heartbeat says {:?} mid-run: it left operational", hb.state);
                                shared.request_stop(StopCause::DriveRebooted);
                            }
                        }
                        // Another master: an NMT command to the drive, or SYNCs beside ours.
                        if let Ok(m) = NmtMessage::decode(f) && m.addresses(node) && m.command != NmtCommand::Start && running {
                            tracing::error!("NMT {:?} to {} from another master mid-run: the drive is no longer under this run's control", m.command, m.target.map_or("every node".to_owned(), |n| format!("node {n}")));
                            // Logged once, by the cycle or here, whichever hears it first
                            // (in lockstep the cycle does not hear the real bus).
                            if shared.first_to_log_nmt(m.command, rx.timestamp) {
                                log_sender.log(DaemonRecord::Drive(DriveStateRecord::ForeignNmt { command: cycle::nmt_name(m.command) }, wall_clock.ns(now)));
                            }
                            shared.request_stop(StopCause::ForeignNmt);
                        }
                        if log_emcy(&rx) {
                            shared.request_stop(StopCause::Emcy);
                        }
                    }
                    Err(e) => {
                        tracing::error!("{e}");
                        shared.request_stop(StopCause::BusError);
                        let _ = (&mut done_rx).await;
                        break;
                    }
                },
                _ = poll.tick() => {
                    let now = Instant::now();
                    // Polled every 5 ms: a poll this late means the host held the process
                    // still (a loaded machine, a debugger, SIGSTOP). The drive's beats of
                    // that time are still to be read (a real drive's in the socket), or an
                    // embedded drive was held still too: the watch starts again.
                    let gap = now.saturating_duration_since(last_poll);
                    last_poll = now;
                    if gap > SUPERVISOR_HELD_STILL {
                        tracing::warn!("the host held this process still for {} ms: the drive's heartbeat watch starts again", gap.as_millis());
                        consumer.resumed(now);
                    }
                    if let Some(HeartbeatEvent::Timeout(n)) = consumer.poll(now) {
                        tracing::error!("heartbeat of node {n} lost");
                        shared.request_stop(StopCause::HeartbeatLost);
                    }
                    // A log that can no longer be written: within a poll (5 ms) of the
                    // writer meeting the error.
                    if !log_failure_seen && let Some(e) = logs.iter().find_map(|h| h.failed().then(|| h.error()).flatten()) {
                        log_failure_seen = true;
                        match cfg.logging.on_error {
                            OnLogError::Stop => {
                                tracing::error!("{e}: stopping (logging.on_error = \"stop\")");
                                shared.request_stop(StopCause::LogFailed);
                            }
                            OnLogError::Continue => tracing::error!("{e}: the run goes on without that log (logging.on_error = \"continue\"); the report counts what was lost"),
                        }
                    }
                }
                _ = status.tick(), if tty => draw_status(&shared, started),
            }
        }
        // What came in the safe stop's last moments and is still queued (the cycle's end
        // and a frame can be ready at once): an EMCY is not lost from the log. As much as a
        // bring-up's worth, so that a busy bus cannot hold the run's end.
        for _ in 0..cycle::HEARD_AT_MOST {
            let Ok(Some(rx)) = bus.read_frame_timeout(Duration::ZERO).await else { break };
            log_emcy(&rx);
        }
        if tty {
            println!();
        }
        signals.abort();
        let (mut summary, cycle_side) = cycle_thread
            .join()
            .map_err(|_| Supervise::Os("cycle thread", std::io::Error::other("panicked")))?;
        // The end's SDO exchanges with the drive: its state where the PDOs stopped, its
        // release. Over an endpoint of their own that hears only its SDO answers, logged
        // as the cycle logged its frames: on the bus, or in lockstep on the cycle side,
        // where the drive is (its answers come at once, on the modeled wire).
        let watched = info.plan.writes.iter().find(|w| w.index == can_protocol::profile::index::CONSUMER_HEARTBEAT).map(|w| w.sub);
        // Its state is asked by SDO where its TPDOs did not confirm the stop: none came
        // (the drive rebooted, was stopped or reset, or its PDOs died), or they stopped
        // part-way (a follower's SYNC producer stopped with it, and a synchronous drive
        // takes no more of the stop's commands), or the drive did not do what they asked.
        let unconfirmed = if summary.pdos_stopped {
            Some("no PDOs at the end")
        } else {
            (!summary.stop_confirmed).then_some("the safe stop not confirmed through the TPDOs")
        };
        if unconfirmed.is_some() || (shared_bus && watched.is_some()) {
            let side = || -> Result<AsyncBus, BusError> {
                let side = match cfg.cycle.pace {
                    Pace::Lockstep => cycle_side,
                    _ => raw.open_sibling()?,
                };
                side.set_filters(&[CanFilter::standard(cob::sdo_tx(node))])?;
                AsyncBus::new(match records {
                    true => Box::new(log::LoggedBus::new(side, final_sender, clock)),
                    false => side,
                })
            };
            match side() {
                Ok(mut side) => {
                    // Its last TPDO is not its state now, or not the state the stop was
                    // to leave it in.
                    if let Some(why) = unconfirmed {
                        final_state_by_sdo(&mut side, node, l, why, &mut summary).await;
                    }
                    // Stopped and disabled: a drive that outlives the run no longer
                    // watches the heartbeat, which stops here. One not confirmed disabled
                    // keeps its watch, and its own reaction.
                    if let Some(sub) = watched
                        && shared_bus
                        && summary.stop_confirmed
                    {
                        info.released = master::release(&mut bring.sdo(&mut side), node, sub).await;
                    }
                }
                // Nothing newer than its last TPDO: that stays the report's state.
                Err(e) if let Some(why) = unconfirmed => tracing::error!("{why}, and no endpoint to ask the drive's state by SDO: {e}; the state reported is the drive's last TPDO's"),
                Err(e) => tracing::warn!("no endpoint to release the drive by SDO: {e}; it still watches the daemon's heartbeat, which ends with the run"),
            }
        }
        heartbeat.abort();
        Ok((summary, info))
    })
}

/// The drive's state by SDO at the end of a run whose stop its TPDOs did not confirm
/// (`why`), into `summary`; a drive found still powered is disabled by SDO first (disable
/// voltage: torque off at once), confirmed by its statusword read until it shows, within
/// the stop timeout.
async fn final_state_by_sdo(
    bus: &mut AsyncBus,
    node: NodeId,
    l: &crate::config::LimitsConfig,
    why: &str,
    summary: &mut CycleSummary,
) {
    let timeout = Duration::from_millis(l.sdo_timeout_ms.into());
    let mut sdo = master::Sdo::new(bus, node, timeout).with_retries(l.sdo_retries);
    match sdo
        .read_uint(can_protocol::profile::index::STATUSWORD, 0, 2)
        .await
    {
        Ok(sw) => {
            let mut state = State::from_statusword(sw as u16);
            let name = |s: Option<State>| {
                s.map_or_else(|| "no CiA 402 state".to_owned(), |s| s.to_string())
            };
            tracing::info!("{why}: statusword 0x{sw:04X} by SDO ({})", name(state));
            if matches!(
                state,
                Some(
                    State::OperationEnabled
                        | State::QuickStopActive
                        | State::SwitchedOn
                        | State::FaultReactionActive
                )
            ) {
                // Still powered and the PDOs gone: the safe stop by SDO, disable
                // voltage, then its state as it shows.
                tracing::warn!(
                    "the drive is still {}: disabling it by SDO (0x6040 = 0)",
                    name(state)
                );
                let stop = Duration::from_millis(l.stop_timeout_ms.into());
                match master::bring_down(&mut sdo, stop, false).await {
                    master::Left::Disabled { state: s, .. } => state = Some(s),
                    left => {
                        if let master::Left::Unconfirmed(why) = &left {
                            tracing::error!("disable by SDO not confirmed: {why}");
                        }
                        if let Ok(sw) = sdo
                            .read_uint(can_protocol::profile::index::STATUSWORD, 0, 2)
                            .await
                        {
                            state = State::from_statusword(sw as u16);
                        }
                    }
                }
            }
            summary.final_state = state;
            summary.final_state_from = "sdo";
            // Not producing torque, whatever brought it there.
            summary.stop_confirmed = matches!(
                state,
                Some(
                    State::SwitchOnDisabled
                        | State::ReadyToSwitchOn
                        | State::NotReadyToSwitchOn
                        | State::Fault
                )
            );
        }
        Err(e) => {
            // Nothing newer than its last TPDO: that stays the report's state (and
            // says so), nothing later is invented.
            tracing::error!(
                "{why}, and no answer to an SDO read of the statusword: {e}; the state reported is the drive's last TPDO's"
            );
        }
    }
}

fn draw_status(s: &Shared, started: Instant) {
    use std::sync::atomic::Ordering::Relaxed;
    let sw = s.statusword.load(Relaxed) as u16;
    let state =
        State::from_statusword(sw).map_or_else(|| format!("0x{sw:04X}"), |st| st.to_string());
    let (r, q, t) = (
        Shared::f64(&s.reference_bits),
        Shared::f64(&s.position_bits),
        Shared::f64(&s.torque_bits),
    );
    let mut out = std::io::stdout().lock();
    let _ = write!(
        out,
        "\r{:7.2} s  cycle {:>7}  ref {:+.4}  pos {:+.4}  err {:+.5} rad  tau {:+7.3} Nm  {}  missed {} overruns {}   ",
        started.elapsed().as_secs_f64(),
        s.cycles.load(Relaxed),
        r,
        q,
        r - q,
        t,
        state,
        s.missed.load(Relaxed),
        s.overruns.load(Relaxed),
    );
    let _ = out.flush();
}

/// The summary's line for [`RunReport::frames_stamped_on_read`]; none for none.
fn stamped_on_read_line(n: Option<u64>) -> Option<String> {
    n.filter(|&n| n > 0).map(|n| {
        format!(
            "frames stamped on read {n}: they came without the kernel's arrival stamp, so their times are when they were read\n"
        )
    })
}

/// The human-readable summary.
pub fn render(r: &RunReport) -> String {
    let t = &r.timing_us;
    let row = |name: &str, s: &cycle::Stats| match s.figures() {
        Some((min, p50, p99, max)) => format!(
            "  {name:<17} min {min:>9.1}  p50 {p50:>9.1}  p99 {p99:>9.1}  max {max:>9.1}  (n = {})\n",
            s.count
        ),
        None => format!("  {name:<17} none (n = 0)\n"),
    };
    let mut s = format!(
        "stop cause: {} (drive {} the stop; final state {}, from its {})\ncycles {}, missed feedback {}, overruns {}, rejected frames {}, frames refused by a full transmit queue {} (in {} cycles)\nfinal error {:+.6} rad\ngains K_P {:.4} K_V {:.4} K_I {:.4} K_U {:.4}\ntiming [us]:\n",
        r.stop_cause.name(),
        if r.stop_confirmed {
            "confirmed"
        } else {
            "did NOT confirm"
        },
        r.final_state
            .map_or_else(|| "unknown".to_owned(), |s| s.to_string()),
        match r.final_state_from {
            "sdo" => "statusword read by SDO (the PDOs had stopped)",
            "tpdo" => "last TPDO",
            _ => "silence: no PDO, no SDO answer",
        },
        r.cycles,
        r.missed_feedback,
        r.overruns,
        r.rejected_frames,
        r.tx_dropped_frames,
        r.tx_queue_full_cycles,
        r.final_error_rad,
        r.gains.kp,
        r.gains.kv,
        r.gains.ki,
        r.gains.ku,
    );
    s.push_str(&row("wake latency", &t.wake_latency));
    s.push_str(&row("SYNC to feedback", &t.sync_to_feedback));
    s.push_str(&row("compute", &t.compute));
    s.extend(cycle::late_syncs_line(r.late_syncs));
    s.extend(stamped_on_read_line(r.frames_stamped_on_read));
    if r.steal_ms.iter().any(|&ms| ms > 0.0) {
        let per_cpu: Vec<String> = r
            .steal_ms
            .iter()
            .enumerate()
            .map(|(k, ms)| format!("cpu{k} {ms:.0} ms"))
            .collect();
        s.push_str(&format!(
            "host steal: {} (a hypervisor ran other work on these CPUs: late cycles follow)\n",
            per_cpu.join(", ")
        ));
    }
    if let Some(sim) = r.simulated_s {
        s.push_str(&format!(
            "speed: {sim:.3} s simulated in {:.3} s to the MCAPs finished: {:.0}x real time\n",
            r.logs_finished_wall_s,
            sim / r.logs_finished_wall_s
        ));
    }
    s.push_str(&format!(
        "MCAP {} ({} messages, {} dropped{})\n",
        r.mcap.display(),
        r.mcap_messages,
        r.mcap_dropped,
        match r.mcap_files.len() {
            0 | 1 => String::new(),
            n => format!(
                "; {n} segments, {} to {}",
                r.mcap_files[0].display(),
                r.mcap_files[n - 1].display()
            ),
        }
    ));
    if let Some(e) = &r.log_error {
        s.push_str(&format!(
            "LOG FAILED: {e} ({} records lost after it)\n",
            r.mcap_lost
        ));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_summary_names_frames_stamped_on_read_only_when_there_were_any() {
        assert_eq!(stamped_on_read_line(None), None);
        assert_eq!(stamped_on_read_line(Some(0)), None);
        let line = stamped_on_read_line(Some(3)).expect("a line");
        assert!(line.starts_with("frames stamped on read 3:"), "{line}");
    }

    /// The configs of the repository, by name.
    fn config(name: &str) -> Config {
        let path = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../configs")
            .join(name);
        let text = std::fs::read_to_string(&path).expect("config");
        Config::from_text(&path, &text).expect("a valid config")
    }

    #[test]
    fn gains_of_gives_the_gains_a_run_reports() {
        // Designed (continuous, discrete) and given.
        for name in ["paper-exp1.toml", "discrete-1khz.toml", "robust-1khz.toml"] {
            let cfg = config(name);
            let (reported, design) = gains_and_report(&cfg).expect("design");
            assert_eq!(gains_of(&cfg).expect("design"), reported, "{name}");
            assert!(design.is_object(), "{name}: a design report");
        }
        assert!(config("robust-1khz.toml").controller.gains.is_some());
        assert!(config("paper-exp1.toml").controller.gains.is_none());
    }
}
