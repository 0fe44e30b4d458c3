//! `hil-daemon`: the command line.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, Subcommand};
use hil_daemon::Config;
use hil_daemon::config::Pace;
use hil_daemon::design::{self, DesignKind};
use hil_daemon::run::{self, Overrides};
use plant_emulator::Partition;

/// Fixed-rate LQ position control of a CiA 402 drive over CANopen.
#[derive(Parser, Debug)]
#[command(name = "hil-daemon", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// LQ design and hybrid stability analysis (seed sections 2-3), before touching a drive.
    Design {
        /// The config file (TOML).
        #[arg(long, value_name = "FILE")]
        config: PathBuf,
        /// Design for this partition instead of the config's: BM-low, BM-high, CM-low, CM-high.
        #[arg(long, value_name = "NAME")]
        partition: Option<Partition>,
        /// The discrete, delay-aware design at the config's cycle period.
        #[arg(long)]
        discrete: bool,
        /// Search a common quadratic Lyapunov function for the four partitions' closed loops
        /// of the config's gains, continuous and as sampled (needs the `lmi` feature).
        #[arg(long, conflicts_with_all = ["synthesize", "partition", "discrete"])]
        certify: bool,
        /// Synthesise gains with a common Lyapunov function for all four sampled, delayed
        /// partitions, a guaranteed cost and the drive's torque bound (needs `lmi`).
        #[arg(long, conflicts_with_all = ["partition", "discrete"])]
        synthesize: bool,
        /// The cycle period to synthesise for \[us\] (default: the config's `cycle.period_us`).
        #[arg(long, value_name = "US", requires = "synthesize",
              value_parser = clap::value_parser!(u32).range(1..))]
        period: Option<u32>,
        /// Write the synthesised gains as a config: the given one with these gains and period.
        /// An existing file is refused.
        #[arg(long, value_name = "FILE", requires = "synthesize")]
        write_config: Option<PathBuf>,
        /// Print one JSON object instead of the table.
        #[arg(long)]
        json: bool,
    },
    /// Bring the drive up and run the fixed-rate LQ cycle; without --iface, against the
    /// emulator in-process.
    Run {
        /// The config file (TOML).
        #[arg(long, value_name = "FILE")]
        config: PathBuf,
        /// SocketCAN interface of the drive (can0, vcan0); absent: the embedded emulator.
        #[arg(long, value_name = "IFACE")]
        iface: Option<String>,
        /// CANopen node id of the drive (overrides `drive.node_id`).
        #[arg(long, value_name = "N", value_parser = clap::value_parser!(u8).range(1..=127))]
        node_id: Option<u8>,
        /// Run length in seconds (overrides `run.duration_s`).
        #[arg(long, value_name = "SECONDS", allow_negative_numbers = true)]
        duration: Option<f64>,
        /// `realtime` (absolute deadlines), `asap` (next SYNC as soon as the cycle is done) or
        /// `lockstep` (asap with the embedded drive on the cycle thread).
        #[arg(long, value_name = "PACE", value_parser = parse_pace)]
        pace: Option<Pace>,
        /// The MCAP file (default: `logging.mcap`, else
        /// `runs/<config name>-<UTC start>.mcap`); an existing one is refused.
        #[arg(long, value_name = "PATH")]
        mcap: Option<PathBuf>,
        /// Replace the MCAP files of an explicit `--mcap` (or `logging.mcap`) that exist.
        #[arg(long)]
        overwrite: bool,
        /// Print the run summary as one JSON object (and no status line).
        #[arg(long)]
        json: bool,
    },
    /// Offline: will the drive of this EDS run this config? Exit 0 usable, 1 not.
    Check {
        /// The config file (TOML).
        #[arg(long, value_name = "FILE")]
        config: PathBuf,
        /// The drive's EDS (or DCF), from its maker.
        #[arg(long, value_name = "DRIVE.eds")]
        eds: PathBuf,
        /// The config of another axis's daemon on the same bus (repeat for each): its load
        /// added, and the axes' setup checked together.
        #[arg(long, value_name = "FILE")]
        beside: Vec<PathBuf>,
        /// Print one JSON object instead of the report.
        #[arg(long)]
        json: bool,
    },
    /// What is on the bus: one drive (--node-id) or every node (--scan). Reads only.
    Probe {
        /// SocketCAN interface (can0, vcan0).
        #[arg(long, value_name = "IFACE")]
        iface: String,
        /// The drive to probe.
        #[arg(long, value_name = "N", value_parser = clap::value_parser!(u8).range(1..=127), conflicts_with = "scan", required_unless_present = "scan")]
        node_id: Option<u8>,
        /// Find the nodes on the bus instead.
        #[arg(long)]
        scan: bool,
        /// How long to listen for heartbeats \[ms\].
        #[arg(long, value_name = "MS", default_value = "1500")]
        listen_ms: u64,
        /// Each SDO answer is awaited this long \[ms\] (with --scan, all answers together).
        #[arg(long, value_name = "MS", default_value = "500")]
        sdo_timeout_ms: u64,
        /// Print JSON instead of the report.
        #[arg(long)]
        json: bool,
    },
    /// What this machine offers the cycle thread: SCHED_FIFO, mlockall, a PREEMPT_RT
    /// kernel, isolated CPUs, steal time, timer slack; with the fix for what is missing.
    RtCheck {
        /// The SCHED_FIFO priority to try (the config's cycle.priority).
        #[arg(long, value_name = "PRIORITY", default_value = "80", value_parser = clap::value_parser!(i32).range(1..=99))]
        priority: i32,
        /// Print JSON instead of the report.
        #[arg(long)]
        json: bool,
    },
    /// Writes a run's records as CSV files (header line, SI units in the column names):
    /// cycles.csv, plant.csv and plant_events.csv (with the emulator's MCAP), events.csv.
    Export {
        /// The daemon's MCAP of the run (of a rotated log, its base name).
        #[arg(value_name = "RUN.mcap")]
        run: PathBuf,
        /// The emulator's MCAP of the same run (the plant's truth).
        #[arg(value_name = "EMULATOR.mcap")]
        emulator: Option<PathBuf>,
        /// The directory to write the CSV files into (created if missing).
        #[arg(long, value_name = "DIR")]
        csv: PathBuf,
        /// Print what was written as one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// Rewrites a log cut short by a crash (SIGKILL, power loss) as a complete, indexed
    /// MCAP holding every whole message it had.
    Recover {
        /// The log that ends early.
        #[arg(value_name = "RUN.mcap")]
        run: PathBuf,
        /// The complete file to write (default: RUN-recovered.mcap beside it); never over
        /// an existing file.
        #[arg(short = 'o', long = "output", value_name = "OUT.mcap")]
        output: Option<PathBuf>,
        /// Print what was written as one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// Runs a grid of configs in lockstep, in parallel, classifies each run and writes
    /// sweep.csv, sweep.json and (for two keys) a sweep.png map with the rho = 1 lines.
    Sweep {
        /// The config the grid starts from.
        #[arg(long, value_name = "FILE")]
        config: PathBuf,
        /// A swept key and its values: KEY=V1,V2,... or KEY=START:STOP:COUNT; repeat for
        /// more keys (the grid is every combination).
        #[arg(long = "set", value_name = "KEY=LIST", required = true)]
        set: Vec<String>,
        /// Runs at once (default: the number of cores).
        #[arg(long, value_name = "N", value_parser = clap::value_parser!(u32).range(1..))]
        jobs: Option<u32>,
        /// Output directory.
        #[arg(long, value_name = "DIR", default_value = "sweep")]
        out: PathBuf,
        /// Simulated seconds per run instead of the config's run.duration_s.
        #[arg(long, value_name = "SECONDS")]
        duration: Option<f64>,
        /// Keep each run's MCAPs in DIR/runs/.
        #[arg(long)]
        keep_runs: bool,
        /// Settling band as a fraction of the step.
        #[arg(long, value_name = "FRACTION", default_value = "0.02", value_parser = parse_band)]
        band: f64,
    },
    /// Step-response figures, limit cycles, time per partition and loop timing of a run.
    Analyze {
        /// The daemon's MCAP of the run (of a rotated log, its base name: the run report's `mcap`).
        #[arg(value_name = "RUN.mcap")]
        run: PathBuf,
        /// The emulator's MCAP of the same run (for the time per partition).
        #[arg(value_name = "EMULATOR.mcap")]
        emulator: Option<PathBuf>,
        /// Settling band as a fraction of the step.
        #[arg(long, value_name = "FRACTION", default_value = "0.02", value_parser = parse_band)]
        band: f64,
        /// Print one JSON object instead of the report.
        #[arg(long)]
        json: bool,
        /// Draw the run like the paper's Figs. 2 and 3 into this PNG.
        #[arg(long, value_name = "OUT.png")]
        plot: Option<PathBuf>,
    },
}

fn parse_band(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v > 0.0 && v < 1.0 => Ok(v),
        _ => Err(format!(
            "band `{s}` must be a fraction of the step between 0 and 1, e.g. 0.02"
        )),
    }
}

fn parse_pace(s: &str) -> Result<Pace, String> {
    match s {
        "realtime" => Ok(Pace::Realtime),
        "asap" => Ok(Pace::Asap),
        "lockstep" => Ok(Pace::Lockstep),
        other => Err(format!(
            "unknown pace `{other}`: use realtime, asap or lockstep"
        )),
    }
}

fn init_tracing(sweep: bool) {
    use tracing_subscriber::prelude::*;
    // A sweep's runs share the process: their log lines would interleave (and the MCAP
    // layer routes to one run at a time), so a sweep prints warnings only and keeps no
    // log lines in the runs' MCAPs.
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| {
        tracing_subscriber::EnvFilter::new(if sweep { "warn" } else { "info" })
    });
    let fmt = tracing_subscriber::fmt::layer()
        .with_writer(std::io::stderr)
        .with_filter(filter);
    let _ = if sweep {
        tracing_subscriber::registry().with(fmt).try_init()
    } else {
        tracing_subscriber::registry()
            .with(fmt)
            .with(hil_daemon::log::McapLayer)
            .try_init()
    };
}

/// The global allocator, counting: the heap in use and its peak, for the run report's
/// `heap_peak_bytes` (constant memory over a long run is a tested property).
struct Counting;

static HEAP_NOW: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
static HEAP_PEAK: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);

// SAFETY: forwards to the system allocator unchanged; only counts.
unsafe impl std::alloc::GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: std::alloc::Layout) -> *mut u8 {
        use std::sync::atomic::Ordering::Relaxed;
        // SAFETY: the caller's layout, passed on.
        let p = unsafe { std::alloc::System.alloc(layout) };
        if !p.is_null() {
            let now = HEAP_NOW.fetch_add(layout.size(), Relaxed) + layout.size();
            HEAP_PEAK.fetch_max(now, Relaxed);
            hil_daemon::cycle::alloc_watch::note_allocation();
        }
        p
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: std::alloc::Layout) {
        // SAFETY: a pointer this allocator gave out, with its layout.
        unsafe { std::alloc::System.dealloc(ptr, layout) };
        HEAP_NOW.fetch_sub(layout.size(), std::sync::atomic::Ordering::Relaxed);
    }
}

#[global_allocator]
static ALLOCATOR: Counting = Counting;

fn main() -> ExitCode {
    hil_log::process::survive_file_size_limit();
    hil_daemon::cycle::alloc_watch::enable();
    let cli = Cli::parse();
    init_tracing(matches!(cli.command, Command::Sweep { .. }));
    match dispatch(cli) {
        Ok(code) => ExitCode::from(code),
        Err(e) => {
            eprintln!(
                "hil-daemon: error: {}",
                hil_log::process::error_line(e.as_ref())
            );
            ExitCode::FAILURE
        }
    }
}

/// A command that SIGINT or SIGTERM stopped: what it says, and the signal's exit status.
fn stopped(said: impl std::fmt::Display, cause: hil_daemon::cycle::StopCause) -> u8 {
    eprintln!("hil-daemon: {said}");
    cause.exit_code()
}

fn dispatch(cli: Cli) -> anyhow::Result<u8> {
    match cli.command {
        Command::Design {
            config,
            partition,
            discrete,
            certify,
            synthesize,
            period,
            write_config,
            json,
        } => {
            let cfg = Config::load(&config)?;
            if certify || synthesize {
                let lmi = LmiRequest {
                    certify,
                    period,
                    write_config,
                    json,
                };
                return design_lmi(&cfg, &config, lmi);
            }
            let report = design_report(&cfg, partition, discrete)?;
            if json {
                println!(
                    "{}",
                    serde_json::to_string_pretty(&report).context("serialising the report")?
                );
            } else {
                print!("{}", design::render(&report));
            }
            Ok(0)
        }
        Command::Run {
            config,
            iface,
            node_id,
            duration,
            pace,
            mcap,
            overwrite,
            json,
        } => {
            run::watch_signals().context("SIGINT and SIGTERM handlers")?;
            let text = std::fs::read_to_string(&config)
                .with_context(|| format!("cannot read config {}", config.display()))?;
            let cfg = Config::load(&config)?;
            let o = Overrides {
                iface,
                node_id,
                duration_s: duration,
                pace,
                mcap,
                json,
                overwrite,
                taps: None,
            };
            let report = match run::run(&cfg, &config, &text, &o) {
                Ok(r) => r,
                Err(e) => match e.stopped_in_order() {
                    Some(cause) => return Ok(stopped(e, cause)),
                    None => return Err(e.into()),
                },
            };
            if json {
                let mut v = serde_json::to_value(&report).context("serialising the summary")?;
                v["heap_peak_bytes"] = HEAP_PEAK.load(std::sync::atomic::Ordering::Relaxed).into();
                v["cycle_allocations"] = hil_daemon::cycle::alloc_watch::count().into();
                println!("{}", serde_json::to_string_pretty(&v)?);
            } else {
                print!("{}", run::render(&report));
            }
            Ok(report.exit_code)
        }
        Command::Check {
            config,
            eds,
            beside,
            json,
        } => {
            let cfg = Config::load(&config)?;
            let beside = beside
                .iter()
                .map(|f| {
                    Ok(hil_daemon::check::Beside {
                        file: f.display().to_string(),
                        config: Config::load(f)?,
                    })
                })
                .collect::<anyhow::Result<Vec<_>>>()?;
            let text = std::fs::read_to_string(&eds)
                .with_context(|| format!("cannot read EDS {}", eds.display()))?;
            let parsed = can_protocol::eds::Eds::parse(&text)
                .map_err(|e| anyhow::anyhow!("EDS {}: {e}", eds.display()))?;
            let node = can_protocol::NodeId::new(cfg.drive.node_id)
                .map_err(|_| anyhow::anyhow!("drive.node_id = {}", cfg.drive.node_id))?;
            let report = hil_daemon::check::check(
                &cfg,
                &config.display().to_string(),
                &parsed,
                &eds.display().to_string(),
                node,
                &beside,
            );
            if json {
                println!(
                    "{}",
                    serde_json::to_string_pretty(&report).context("serialising the report")?
                );
            } else {
                print!("{}", hil_daemon::check::render(&report));
            }
            Ok(if report.usable { 0 } else { 1 })
        }
        Command::Probe {
            iface,
            node_id,
            scan,
            listen_ms,
            sdo_timeout_ms,
            json,
        } => {
            let bus = can_protocol::bus::SocketCanBus::open(&iface)?;
            let rt = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
                .context("tokio runtime")?;
            let listen = std::time::Duration::from_millis(listen_ms);
            let timeout = std::time::Duration::from_millis(sdo_timeout_ms);
            rt.block_on(async {
                let mut bus = can_protocol::bus::AsyncBus::new(Box::new(bus))?;
                match (node_id, scan) {
                    (Some(n), _) => {
                        let node = can_protocol::NodeId::new(n)
                            .map_err(|_| anyhow::anyhow!("node id {n}"))?;
                        let r = hil_daemon::probe::probe(&mut bus, node, listen, timeout).await?;
                        if json {
                            println!("{}", serde_json::to_string_pretty(&r)?);
                        } else {
                            print!("{}", hil_daemon::probe::render(&r));
                        }
                        Ok(if r.device_type.is_some() { 0 } else { 1 })
                    }
                    (None, _) => {
                        let nodes = hil_daemon::probe::scan(&mut bus, listen, timeout).await?;
                        if json {
                            println!("{}", serde_json::to_string_pretty(&nodes)?);
                        } else {
                            if nodes.is_empty() {
                                println!("no node answered on {iface}");
                            }
                            for n in &nodes {
                                println!(
                                    "node {:3}: {}, device type {}",
                                    n.node,
                                    n.nmt_state.map_or_else(
                                        || "no heartbeat".to_owned(),
                                        |s| format!("heartbeat {s:?}")
                                    ),
                                    n.device_type.map_or_else(
                                        || "no SDO answer".to_owned(),
                                        |t| format!("0x{t:08X}")
                                    )
                                );
                            }
                        }
                        Ok(if nodes.is_empty() { 1 } else { 0 })
                    }
                }
            })
        }
        Command::RtCheck { priority, json } => {
            let r = hil_daemon::rt_check::check(priority);
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                print!("{}", hil_daemon::rt_check::render(&r));
            }
            Ok(0)
        }
        Command::Export {
            run,
            emulator,
            csv,
            json,
        } => {
            run::watch_signals().context("SIGINT and SIGTERM handlers")?;
            let e = match hil_daemon::export::export(&run, emulator.as_deref(), &csv) {
                Ok(e) => e,
                Err(e @ hil_daemon::export::ExportError::Interrupted(cause)) => {
                    return Ok(stopped(format!("export {e}"), cause));
                }
                Err(e) => return Err(e.into()),
            };
            if e.truncated {
                eprintln!(
                    "hil-daemon: warning: a log ends early (crash?); exported up to where it ends (hil-daemon recover rewrites it as a complete file)"
                );
            }
            if json {
                println!("{}", serde_json::to_string_pretty(&e)?);
            } else {
                for t in &e.tables {
                    println!(
                        "{}: {} rows, {} columns",
                        t.path.display(),
                        t.rows,
                        t.columns.len()
                    );
                }
            }
            Ok(0)
        }
        Command::Recover { run, output, json } => {
            let output = output.unwrap_or_else(|| {
                let stem = run
                    .file_stem()
                    .map_or_else(|| "run".into(), |s| s.to_string_lossy().into_owned());
                run.with_file_name(format!("{stem}-recovered.mcap"))
            });
            run::watch_signals().context("SIGINT and SIGTERM handlers")?;
            let r = match hil_log::recover_until(&run, &output, &|| run::signalled().is_some()) {
                Ok(r) => r,
                Err(e @ hil_log::ReadError::Stopped { .. }) => {
                    let cause = run::signalled().unwrap_or(hil_daemon::cycle::StopCause::Sigint);
                    return Ok(stopped(format!("recover {e} ({})", cause.name()), cause));
                }
                Err(e) => return Err(e.into()),
            };
            if json {
                let mut v = serde_json::to_value(&r)?;
                v["output"] = serde_json::json!(output);
                println!("{}", serde_json::to_string_pretty(&v)?);
            } else {
                println!(
                    "{}: {} messages and {} metadata records from {}{} ({} bytes)",
                    output.display(),
                    r.messages,
                    r.metadata,
                    run.display(),
                    if r.input_truncated {
                        ", which ended early"
                    } else {
                        ", which was complete already"
                    },
                    r.bytes
                );
            }
            Ok(0)
        }
        Command::Sweep {
            config,
            set,
            jobs,
            out,
            duration,
            keep_runs,
            band,
        } => {
            use hil_daemon::sweep;
            run::watch_signals().context("SIGINT and SIGTERM handlers")?;
            let axes = set
                .iter()
                .map(|s| sweep::parse_set(s))
                .collect::<Result<Vec<_>, _>>()?;
            if let Some(d) = duration
                && !(d.is_finite() && d > 0.0)
            {
                anyhow::bail!("--duration {d}: must be a positive number of seconds");
            }
            let jobs = jobs.map_or_else(
                || std::thread::available_parallelism().map_or(1, |n| n.get()),
                |j| j as usize,
            );
            let o = sweep::Options {
                jobs,
                out: out.clone(),
                duration_s: duration,
                keep_runs,
                band_fraction: band,
                progress: std::io::IsTerminal::is_terminal(&std::io::stderr()),
            };
            let started = std::time::Instant::now();
            let outcome = sweep::sweep(&config, &axes, &o)?;
            let mut counts = std::collections::BTreeMap::<&str, usize>::new();
            for r in &outcome.rows {
                *counts.entry(r.class.as_str()).or_default() += 1;
            }
            println!(
                "{} runs in {:.1} s on {jobs} threads: {}",
                outcome.rows.len(),
                started.elapsed().as_secs_f64(),
                counts
                    .iter()
                    .map(|(c, n)| format!("{n} {c}"))
                    .collect::<Vec<_>>()
                    .join(", ")
            );
            for f in &outcome.files {
                println!("wrote {}", f.display());
            }
            if let Some(why) = &outcome.no_map {
                println!("{why}");
            }
            if let Some(cause) = outcome.interrupted {
                return Ok(cause.exit_code());
            }
            let failed = outcome.rows.iter().filter(|r| r.class == "failed").count();
            Ok(u8::from(failed > 0))
        }
        Command::Analyze {
            run,
            emulator,
            band,
            json,
            plot,
        } => {
            let run_name = run.display().to_string();
            if let Some(out) = &plot {
                hil_daemon::plot::check_out(out)?;
            }
            // Each log is read (decompressed, parsed) once, for the analysis and the plot;
            // a rotated log's segments as one.
            let run_back = hil_daemon::analyze::read_path(&run)?;
            let emu_back = emulator
                .as_deref()
                .map(hil_daemon::analyze::read_path)
                .transpose()?;
            let emu_name = emulator
                .as_ref()
                .map(|e| e.display().to_string())
                .unwrap_or_default();
            let a = hil_daemon::analyze::analyze(
                (&run_name, &run_back),
                emu_back.as_ref().map(|e| (emu_name.as_str(), e)),
                hil_daemon::analyze::Options {
                    band_fraction: band,
                },
            )?;
            if a.truncated {
                eprintln!(
                    "hil-daemon: warning: a log ends early (crash?); analysed up to where it ends (hil-daemon recover rewrites it as a complete file)"
                );
            }
            if let Some(out) = plot {
                let samples = hil_daemon::analyze::samples(&run_name, &run_back)?;
                let truth = emu_back
                    .as_ref()
                    .map(hil_daemon::analyze::Recorded::truth)
                    .unwrap_or_default();
                let title = format!(
                    "{}{}",
                    run.display(),
                    emulator
                        .as_ref()
                        .map(|e| format!(" + {}", e.display()))
                        .unwrap_or_default()
                );
                hil_daemon::plot::plot(&out, &title, samples, &truth)?;
            }
            if json {
                println!(
                    "{}",
                    serde_json::to_string_pretty(&a).context("serialising the analysis")?
                );
            } else {
                print!("{}", hil_daemon::analyze::render(&a));
            }
            Ok(0)
        }
    }
}

/// What `design --certify` or `--synthesize` was asked.
struct LmiRequest {
    certify: bool,
    period: Option<u32>,
    write_config: Option<PathBuf>,
    json: bool,
}

/// `design --certify` / `--synthesize`: exit 0 when the sampled loop is certified (or gains
/// exist at the period asked for), 1 when not.
#[cfg(feature = "lmi")]
fn design_lmi(cfg: &Config, config_path: &std::path::Path, req: LmiRequest) -> anyhow::Result<u8> {
    use hil_daemon::design::{certify, synthesize};
    let print = |json: String, text: String| {
        if req.json {
            println!("{json}");
        } else {
            print!("{text}");
        }
    };
    if req.certify {
        let gains = run::gains_of(cfg)?;
        let c = certify::certify(&cfg.plant, &gains, cfg.cycle.period_s());
        print(serde_json::to_string_pretty(&c)?, certify::render(&c));
        return Ok(if c.sampled.feasible { 0 } else { 1 });
    }
    let drive_max = cfg.drive.max_torque_nm();
    let period_s = req
        .period
        .map_or(cfg.cycle.period_s(), |us| f64::from(us) * 1e-6);
    let mut at_period = cfg.clone();
    at_period.cycle.period_us = (period_s * 1e6).round() as u32;
    let shortest = 1.0 / hil_daemon::check::bus_load(&at_period, cfg.bus.bitrate).max_rate_hz_worst;
    let s = synthesize::synthesize(
        &cfg.plant,
        &synthesize::Request {
            period_s,
            weights: cfg.controller.weights(),
            max_torque_nm: cfg
                .limits
                .torque_limit_nm
                .unwrap_or(drive_max)
                .min(drive_max),
            step_rad: 1.0,
            shortest_period_s: shortest.min(period_s),
        },
    );
    if let Some(out) = &req.write_config {
        if s.gains.is_none() {
            anyhow::bail!(
                "no gains were synthesised, so {} was not written",
                out.display()
            );
        }
        let source = std::fs::read_to_string(config_path)
            .with_context(|| format!("reading {}", config_path.display()))?;
        let text = synthesize::config_text(&source, &config_path.display().to_string(), &s)
            .map_err(anyhow::Error::msg)?;
        let mut f = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(out)
            .with_context(|| {
                format!(
                    "writing {} (an existing file is not replaced)",
                    out.display()
                )
            })?;
        std::io::Write::write_all(&mut f, text.as_bytes())
            .with_context(|| format!("writing {}", out.display()))?;
        eprintln!("wrote {}", out.display());
    }
    print(serde_json::to_string_pretty(&s)?, synthesize::render(&s));
    let at_requested = s.period_s.is_some_and(|t| (t - period_s).abs() < 1e-12);
    Ok(if at_requested { 0 } else { 1 })
}

#[cfg(not(feature = "lmi"))]
fn design_lmi(_: &Config, _: &std::path::Path, req: LmiRequest) -> anyhow::Result<u8> {
    let _ = (req.certify, req.period, req.write_config, req.json);
    anyhow::bail!(
        "design --certify and --synthesize need an SDP solver: this hil-daemon was built without \
         the `lmi` feature (install Debian's libopenblas-dev, then build with `--features lmi`)"
    )
}

/// The report `design` prints: the configured (or overridden) design, or explicit gains.
fn design_report(
    cfg: &Config,
    partition: Option<Partition>,
    discrete: bool,
) -> anyhow::Result<design::Report> {
    let period = cfg.cycle.period_s();
    let kind = if discrete || cfg.controller.discrete {
        DesignKind::Discrete
    } else {
        DesignKind::Continuous
    };
    let Some(p) = partition.or(cfg.controller.design) else {
        let gains = cfg
            .controller
            .gains
            .context("config has neither a design partition nor gains")?;
        return Ok(design::report_gains(&cfg.plant, &gains, period));
    };
    let weights = cfg.controller.weights();
    let d = match kind {
        DesignKind::Continuous => design::design_continuous(&cfg.plant, p, &weights, period)?,
        DesignKind::Discrete => design::design_discrete(&cfg.plant, p, &weights, period)?,
    };
    Ok(design::report(&cfg.plant, &d))
}
