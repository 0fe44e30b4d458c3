//! `hil-daemon`: the command line.

use std::process::ExitCode;

use clap::{Parser, Subcommand};
use hil_daemon::config::Pace;

mod commands;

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
    Design(commands::design::Args),
    /// Bring the drive up and run the fixed-rate LQ cycle; without --iface, against the
    /// emulator in-process.
    Run(commands::run::Args),
    /// Offline: will the drive of this EDS run this config? Exit 0 usable, 1 not.
    Check(commands::check::Args),
    /// What is on the bus: one drive (--node-id) or every node (--scan). Reads only.
    Probe(commands::probe::Args),
    /// What this machine offers the cycle thread: SCHED_FIFO, mlockall, a PREEMPT_RT
    /// kernel, isolated CPUs, steal time, timer slack; with the fix for what is missing.
    RtCheck(commands::rt_check::Args),
    /// Writes a run's records as CSV files (header line, SI units in the column names):
    /// cycles.csv, plant.csv and plant_events.csv (with the emulator's MCAP), events.csv.
    Export(commands::export::Args),
    /// Rewrites a log cut short by a crash (SIGKILL, power loss) as a complete, indexed
    /// MCAP holding every whole message it had.
    Recover(commands::recover::Args),
    /// Runs a grid of configs in lockstep, in parallel, classifies each run and writes
    /// sweep.csv, sweep.json and (for two keys) a sweep.png map with the rho = 1 lines.
    Sweep(commands::sweep::Args),
    /// Step-response figures, limit cycles, time per partition and loop timing of a run.
    Analyze(commands::analyze::Args),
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
    init_tracing(matches!(cli.command, Command::Sweep(_)));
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

/// The command asked for; its exit code.
fn dispatch(cli: Cli) -> anyhow::Result<u8> {
    match cli.command {
        Command::Design(args) => commands::design::run(args),
        Command::Run(args) => commands::run::run(args),
        Command::Check(args) => commands::check::run(args),
        Command::Probe(args) => commands::probe::run(args),
        Command::RtCheck(args) => commands::rt_check::run(args),
        Command::Export(args) => commands::export::run(args),
        Command::Recover(args) => commands::recover::run(args),
        Command::Sweep(args) => commands::sweep::run(args),
        Command::Analyze(args) => commands::analyze::run(args),
    }
}
