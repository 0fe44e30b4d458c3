//! What a run is wired to: the endpoints (the caller's, an interface, or the embedded
//! emulated drive, threaded or in lockstep), its log files and their paths.

use super::*;

/// A log's sender for this pace. Records are dropped when the writer falls behind in real
/// time (a cycle must not wait for a disk), never in virtual time (`asap`, `lockstep`):
/// there the loop outruns the writer and waits for it, which costs only wall time. Every
/// producer waits, not only the cycle thread: one that keeps the channel full leaves the
/// others (the tokio side, log lines) no room (a loaded 60 s lockstep run lost one record
/// so). In `asap` a wait is at most the writer's batch interval (10 ms), well inside the
/// pace's feedback window (100 periods) and the emulated drive's SYNC window.
pub(super) fn sender_for<R: hil_log::LogRecord>(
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
pub(super) const ASAP_IDLE_SPIN: Duration = Duration::from_micros(50);

/// `run.mcap` -> `run-emulator.mcap`.
pub fn emulator_mcap_path(mcap: &Path) -> PathBuf {
    let stem = mcap
        .file_stem()
        .map_or_else(|| "run".into(), |s| s.to_string_lossy().into_owned());
    mcap.with_file_name(format!("{stem}-emulator.mcap"))
}

/// The first file of the run logging to `mcap` that exists already: the daemon's or the
/// embedded emulator's, whole or as segments.
pub(super) fn log_files_taken(mcap: &Path) -> Option<PathBuf> {
    hil_log::existing_file(mcap).or_else(|| hil_log::existing_file(&emulator_mcap_path(mcap)))
}

/// `runs/<config name>-<UTC start time>.mcap` (e.g. `runs/paper-exp2-20261215T143313Z.mcap`),
/// with `-2`, `-3`, ... when a run of the same second has it already: no run replaces
/// another's log.
pub(super) fn default_mcap(config_path: &Path, started: std::time::SystemTime) -> PathBuf {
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

/// This run's identity, in the `run` metadata of both its MCAPs (the embedded drive's too),
/// so that `analyze` and `export` tell an emulator log of this run from another's where
/// their log times cannot (two lockstep runs made a second apart span the same minute):
/// the Unix time of the start, the process, and how many runs the process made before (a
/// sweep's).
pub(super) fn new_run_id() -> String {
    static RUNS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let unix_ns = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos());
    let n = RUNS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    format!("{unix_ns}-{}-{n}", std::process::id())
}

pub(super) fn run_metadata(id: &str) -> BTreeMap<String, String> {
    BTreeMap::from([(log::RUN_ID_KEY.to_owned(), id.to_owned())])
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

/// The cycle thread's side of the bus: its endpoint, or in lockstep the embedded drive,
/// taken over from its thread once bring-up is done.
pub(super) enum CycleSide<'a> {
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

/// What a run's log files are made of and where they go.
pub(super) struct RunFiles<'a> {
    pub(super) config_path: &'a Path,
    pub(super) config_text: &'a str,
    pub(super) run_id: &'a str,
    /// The daemon's MCAP (the embedded drive's goes beside it).
    pub(super) mcap: &'a Path,
    pub(super) rotation: hil_log::Rotation,
    /// Taps in place of files (a sweep's runs).
    pub(super) taps: Option<&'a dyn RunTaps>,
}

impl RunFiles<'_> {
    /// The `config` metadata record: what ran, so each file (each segment) stands on its
    /// own.
    pub(super) fn config_metadata(&self) -> BTreeMap<String, String> {
        BTreeMap::from([
            ("path".to_owned(), self.config_path.display().to_string()),
            ("toml".to_owned(), self.config_text.to_owned()),
        ])
    }
}

/// The run's two endpoints, and what stands behind them.
pub(super) struct Wiring {
    pub(super) tokio_side: Box<dyn Bus>,
    pub(super) cycle_side: Box<dyn Bus>,
    pub(super) wired: Wired,
}

/// What the endpoints are: the caller's, an interface's, or the embedded emulated drive's.
pub(super) enum Wired {
    /// The caller's ([`Endpoints`]).
    Given,
    /// A SocketCAN interface, checked before it was opened.
    Interface {
        report: can_protocol::bus::interface::InterfaceReport,
        stamped_on_read: can_protocol::bus::StampedOnRead,
    },
    /// The embedded emulated drive on an in-process bus: on its own thread, until a
    /// lockstep run hands it over to the cycle thread (`lockstep`: its bus).
    Embedded {
        emulator: Option<InProcEmulator>,
        log: Option<McapLog<EmulatorRecord>>,
        lockstep: Option<InProcBus>,
    },
}

/// What the wiring leaves for the report once the run is over.
#[derive(Default)]
pub(super) struct Ended {
    pub(super) interface: Option<can_protocol::bus::interface::InterfaceReport>,
    pub(super) stamped_on_read: Option<can_protocol::bus::StampedOnRead>,
    pub(super) emulator_mcap: Option<PathBuf>,
    pub(super) emulator_log: Option<LogSummary>,
}

impl Wiring {
    /// The endpoints for `cfg`: the caller's, the interface's (checked first: there, up, at
    /// the config's bit rate), or the embedded drive's, started with its log.
    pub(super) fn open(
        cfg: &Config,
        endpoints: Option<Endpoints>,
        files: &RunFiles<'_>,
    ) -> Result<Self, RunError> {
        match (endpoints, &cfg.bus.iface) {
            (Some(_), _) if cfg.cycle.pace == Pace::Lockstep => Err(RunError::Invalid(
                "cycle.pace = \"lockstep\" runs the embedded emulated drive only".into(),
            )),
            (Some(e), _) => Ok(Self {
                tokio_side: e.tokio_side,
                cycle_side: e.cycle_side,
                wired: Wired::Given,
            }),
            (None, Some(iface)) => Self::interface(cfg, iface),
            (None, None) => Self::embedded(cfg, files),
        }
    }

    fn interface(cfg: &Config, iface: &str) -> Result<Self, RunError> {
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
        let b = SocketCanBus::open(iface)?;
        let stamped_on_read = b.stamped_on_read();
        let sibling = b.open_sibling()?;
        Ok(Self {
            tokio_side: Box::new(b),
            cycle_side: sibling,
            wired: Wired::Interface {
                report,
                stamped_on_read,
            },
        })
    }

    fn embedded(cfg: &Config, files: &RunFiles<'_>) -> Result<Self, RunError> {
        let bus = if cfg.bus.wire_model {
            InProcBus::with_wire_model("in-process", wire_model(cfg))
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
        let file = emulator_file(cfg, files.rotation);
        // The embedded emulator logs its truth beside the daemon's MCAP.
        let (log, sender) = if cfg.logging.cycle_records {
            let log = emulator_log(cfg, files)?;
            let sender = plant_emulator::record::keeping(
                sender_for(cfg.cycle.pace, log.sender()),
                file.log_frames,
                file.log_plant_events,
            );
            (Some(log), Some(sender))
        } else {
            (None, None)
        };
        // The drive stands for hardware with its own processor, and the cycle waits on
        // it: just below the cycle thread.
        let (priority, cpu) = (
            cfg.cycle.priority.map(|p| (p - 1).max(1)),
            cfg.cycle.drive_cpu,
        );
        let emulator = InProcEmulator::spawn_with(&bus, &file, sender, move || {
            cycle::thread_plan("embedded drive thread", priority, cpu);
        })
        .map_err(|source| RunError::Os {
            what: "starting the embedded emulator",
            source,
        })?;
        Ok(Self {
            tokio_side: Box::new(a),
            cycle_side: Box::new(c),
            wired: Wired::Embedded {
                emulator: Some(emulator),
                log,
                lockstep: (cfg.cycle.pace == Pace::Lockstep).then(|| bus.clone()),
            },
        })
    }

    /// The embedded drive's log, if it keeps one.
    pub(super) fn emulator_log(&self) -> Option<&McapLog<EmulatorRecord>> {
        match &self.wired {
            Wired::Embedded { log, .. } => log.as_ref(),
            _ => None,
        }
    }
}

impl Wired {
    /// The cycle thread's side: its endpoint, or in lockstep the embedded drive itself
    /// (its thread's CPU time to the hand-over into `cpu`).
    pub(super) fn cycle_side<'a>(
        mut self,
        endpoint: Box<dyn Bus>,
        cfg: &Config,
        cpu: &'a mut Option<f64>,
    ) -> (CycleSide<'a>, Self) {
        if let Self::Embedded {
            emulator,
            lockstep: lockstep @ Some(_),
            ..
        } = &mut self
            && let (Some(bus), Some(emulator)) = (lockstep.take(), emulator.take())
        {
            let side = CycleSide::Lockstep {
                bus,
                emulator,
                heard: endpoint,
                wire: wire_model(cfg),
                cpu,
            };
            return (side, self);
        }
        (CycleSide::Bus(endpoint), self)
    }

    /// After the supervisor: the embedded drive stopped (its thread's CPU time into
    /// `cpu`, where it still ran one) and its log finished.
    pub(super) fn end(self, cpu: &mut Option<f64>) -> Result<Ended, RunError> {
        match self {
            Self::Given => Ok(Ended::default()),
            Self::Interface {
                report,
                stamped_on_read,
            } => Ok(Ended {
                interface: Some(report),
                stamped_on_read: Some(stamped_on_read),
                ..Ended::default()
            }),
            Self::Embedded { emulator, log, .. } => {
                if let Some(e) = emulator {
                    *cpu = e.stop_timed().ok().map(|(_, c)| c);
                }
                let (emulator_mcap, emulator_log) = match log {
                    Some(log) => (Some(log.path().to_owned()), Some(log.finish()?)),
                    None => (None, None),
                };
                Ok(Ended {
                    emulator_mcap,
                    emulator_log,
                    ..Ended::default()
                })
            }
        }
    }
}

/// The in-process bus's wire at the config's bit rate.
fn wire_model(cfg: &Config) -> WireModel {
    WireModel {
        bitrate: cfg.bus.bitrate,
        ..WireModel::one_megabit()
    }
}

/// The embedded drive's MCAP (or tap), begun with what the run is.
fn emulator_log(cfg: &Config, files: &RunFiles<'_>) -> Result<McapLog<EmulatorRecord>, RunError> {
    let path = emulator_mcap_path(files.mcap);
    let log = match files.taps {
        Some(taps) => McapLog::tap(&path, 1 << 16, taps.emulator())?,
        None => McapLog::<EmulatorRecord>::create_with(
            &path,
            plant_emulator::record::channels(),
            1 << 16,
            files.rotation,
            cfg.logging.compression,
        )?,
    };
    log.metadata("config", files.config_metadata());
    log.metadata(log::RUN_METADATA, run_metadata(files.run_id));
    Ok(log)
}
