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
use plant_emulator::record::EmulatorRecord;
use plant_emulator::runner::InProcEmulator;
use serde::Serialize;

use crate::config::{Config, OnLogError, Pace};
use crate::controller::Controller;
use crate::cycle::{self, CycleSetup, CycleSummary, Scaling, Shared, StopCause};
use crate::design::{self, DesignKind, Gains};
use crate::drive_plan::PlanInput;
use crate::log::{self, DaemonRecord, DriveStateRecord};
use crate::master::{self, BringUp, BringUpError, DriveInfo};

mod report;
mod signals;
mod supervise;
mod wiring;

pub use report::*;
pub use signals::*;
pub use supervise::*;
pub use wiring::*;

/// Where a run's records go in place of its two MCAPs (a sweep's runs, which the offline
/// workbench classifies from the records as they are made): a tap for each log.
pub trait RunTaps: Send + Sync + std::fmt::Debug {
    /// The daemon's log's tap.
    fn daemon(&self) -> Box<dyn hil_log::Tap<DaemonRecord>>;
    /// The emulator's log's tap.
    fn emulator(&self) -> Box<dyn hil_log::Tap<EmulatorRecord>>;
}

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
    pub taps: Option<std::sync::Arc<dyn RunTaps>>,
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
        .unwrap_or(plant_model::Partition::ContactLow);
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
    let cfg = with_overrides(cfg, o)?;
    let rotation = cfg.logging.rotation().map_err(RunError::Invalid)?;
    if let Some(cause) = signalled() {
        // Before any log is begun or the bus opened.
        return Err(RunError::Interrupted(cause));
    }
    let run_id = new_run_id();
    // Held to the end of the run (dropped with this function's locals).
    let _cpu_latency = take_the_host(&cfg, rotation);
    let (gains, design_json) = gains_and_report(&cfg)?;
    let mcap_path = mcap_path(&cfg, o, config_path)?;
    let (node, master_node, shared_bus) = parties(&cfg, endpoints.is_some())?;
    let files = RunFiles {
        config_path,
        config_text,
        run_id: &run_id,
        mcap: &mcap_path,
        rotation,
        taps: o.taps.as_deref(),
    };
    // The bus first: a bad interface leaves no output behind.
    let wiring = Wiring::open(&cfg, endpoints, &files)?;
    let mcap = daemon_log(&cfg, &files, &design_json)?;
    let mut healths = vec![mcap.health()];
    healths.extend(wiring.emulator_log().map(McapLog::health));
    let clock = LogClock::new();
    // Wall-clock records (log lines, the tokio side's) move with a lockstep run's timeline.
    let wall_clock = LeadClock::new(clock, hil_log::Lead::default());
    log::set_sink(Some((
        sender_for(cfg.cycle.pace, mcap.sender()),
        wall_clock.clone(),
    )));
    let embedded = wiring.emulator_log().is_some();
    let Wiring {
        tokio_side,
        cycle_side,
        wired,
    } = wiring;
    let mut emulator_cpu = None;
    let (side, wired) = wired.cycle_side(cycle_side, &cfg, &mut emulator_cpu);
    let ends = Ends {
        node,
        master_node,
        clock,
        wall_clock,
        json: o.json,
        shared_bus,
        embedded,
    };
    let result = runtime().and_then(|rt| {
        rt.block_on(supervise(
            &cfg, gains, tokio_side, side, &mcap, &healths, ends,
        ))
    });
    log::set_sink(None);
    let logs = finish_logs(mcap, wired, &result, &mut emulator_cpu)?;
    let (summary, drive) = match result {
        Ok(r) => r,
        Err(e) => return Err(e.into_run_error(mcap_path)),
    };
    let finished = Finished {
        log: logs.daemon,
        logs_finished: logs.at,
        ended: logs.ended,
        emulator_cpu,
        steal_before,
        log_error: logs.error,
        gains,
        mcap_path,
    };
    Ok(report(&cfg, summary, drive, finished))
}

/// The logs at the run's end.
struct Logs {
    daemon: LogSummary,
    /// When the last was finished.
    at: Instant,
    ended: Ended,
    /// The first error of either log.
    error: Option<String>,
}

/// After the supervisor: the embedded drive stopped, its log finished, the daemon's log
/// finished with how the run ended (for `analyze` and its classification to read back).
fn finish_logs(
    mcap: McapLog<DaemonRecord>,
    wired: Wired,
    result: &Result<(CycleSummary, DriveInfo), Supervise>,
    emulator_cpu: &mut Option<f64>,
) -> Result<Logs, RunError> {
    let ended = wired.end(emulator_cpu)?;
    if let Ok((summary, _)) = result {
        mcap.metadata(
            "stop",
            BTreeMap::from([
                ("cause".to_owned(), summary.stop_cause.name().to_owned()),
                ("confirmed".to_owned(), summary.stop_confirmed.to_string()),
            ]),
        );
    }
    let daemon: LogSummary = mcap.finish()?;
    let at = Instant::now();
    let error = daemon.error.clone().or_else(|| {
        let emulator = ended.emulator_log.as_ref();
        emulator.and_then(|s| s.error.clone())
    });
    if let Some(e) = &error {
        tracing::error!("{e}: the log holds what was written before it");
    }
    Ok(Logs {
        daemon,
        at,
        ended,
        error,
    })
}

/// The drive's node, the daemon's, and whether the bus is shared: the drive outlives the
/// run, and another master can share its bus, unless it is the embedded drive on its own
/// bus (which has no SYNC producer to follow).
fn parties(cfg: &Config, given: bool) -> Result<(NodeId, NodeId, bool), RunError> {
    let node = NodeId::new(cfg.drive.node_id).map_err(|e| RunError::Invalid(e.to_string()))?;
    let master_node =
        NodeId::new(cfg.bus.master_node_id).map_err(|e| RunError::Invalid(e.to_string()))?;
    let shared_bus = given || cfg.bus.iface.is_some();
    if !shared_bus && !cfg.cycle.sync_producer {
        return Err(RunError::Invalid(
            "cycle.sync_producer = false follows another SYNC producer on an interface; the embedded emulated drive's bus has none: give --iface (bus.iface), or set cycle.sync_producer = true".into(),
        ));
    }
    Ok((node, master_node, shared_bus))
}

/// `cfg` with the command line's overrides, validated.
fn with_overrides(cfg: &Config, o: &Overrides) -> Result<Config, RunError> {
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
    Ok(cfg)
}

/// The run's place on the host (the thread plan: everything started from here, tokio and
/// the MCAP writers, stays off the cycle thread's core; the cycle thread and the drive
/// thread pin themselves), and the CPU latency request, held while the result lives.
fn take_the_host(cfg: &Config, rotation: hil_log::Rotation) -> Option<cycle::CpuLatency> {
    if let Some(c) = cfg.cycle.cpu {
        cycle::keep_off_cpu(c);
    }
    let latency = cfg
        .cycle
        .cpu_dma_latency_us
        .and_then(cycle::hold_cpu_latency);
    if cfg.run.duration_s.is_infinite() && !rotation.splits() {
        tracing::warn!(
            "an open-ended run logs into one growing file: set logging.max_file_mb or logging.max_file_s to rotate it"
        );
    }
    latency
}

/// The daemon's MCAP path: the one given (never over another run's log by accident), or
/// the default beside the config's name.
fn mcap_path(cfg: &Config, o: &Overrides, config_path: &Path) -> Result<PathBuf, RunError> {
    let Some(p) = o.mcap.clone().or_else(|| cfg.logging.mcap.clone()) else {
        return Ok(default_mcap(config_path, std::time::SystemTime::now()));
    };
    if let Some(f) = log_files_taken(&p)
        && !o.overwrite
    {
        return Err(RunError::Invalid(format!(
            "{} exists (another run's log?): pass --overwrite to replace it, or give another --mcap",
            f.display()
        )));
    }
    Ok(p)
}

/// The daemon's log, begun with what the run is: its id, config, design and versions.
fn daemon_log(
    cfg: &Config,
    files: &RunFiles<'_>,
    design_json: &serde_json::Value,
) -> Result<McapLog<DaemonRecord>, RunError> {
    let mcap = match files.taps {
        Some(taps) => McapLog::tap(files.mcap, cfg.logging.channel_capacity, taps.daemon())?,
        None => McapLog::<DaemonRecord>::create_with(
            files.mcap,
            log::channels(),
            cfg.logging.channel_capacity,
            files.rotation,
            cfg.logging.compression,
        )?,
    };
    mcap.metadata(log::RUN_METADATA, run_metadata(files.run_id));
    mcap.metadata("config", files.config_metadata());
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
    Ok(mcap)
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
