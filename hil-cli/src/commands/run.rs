//! `hil-daemon run`: the drive brought up and the fixed-rate LQ cycle run on it.
//!
//! Its reference is `docs/commands/run.md`; its flags' doc comments are its `--help`.

use std::path::PathBuf;

use anyhow::Context;
use hil_daemon::Config;
use hil_daemon::config::Pace;
use hil_daemon::run::{self, Overrides};

use crate::{HEAP_PEAK, parse_pace, stopped};

// The flags of `hil-daemon run` (the command's about is its variant's doc comment).
#[derive(clap::Args, Debug)]
#[command(after_long_help = "Reference: docs/commands/run.md")]
pub struct Args {
    /// The config file (TOML).
    #[arg(long, value_name = "FILE")]
    pub config: PathBuf,
    /// SocketCAN interface of the drive (can0, vcan0); absent: the embedded emulator.
    #[arg(long, value_name = "IFACE")]
    pub iface: Option<String>,
    /// CANopen node id of the drive (overrides `drive.node_id`).
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u8).range(1..=127))]
    pub node_id: Option<u8>,
    /// Run length in seconds (overrides `run.duration_s`).
    #[arg(long, value_name = "SECONDS", allow_negative_numbers = true)]
    pub duration: Option<f64>,
    /// `realtime` (absolute deadlines), `asap` (next SYNC as soon as the cycle is done) or
    /// `lockstep` (asap with the embedded drive on the cycle thread).
    #[arg(long, value_name = "PACE", value_parser = parse_pace)]
    pub pace: Option<Pace>,
    /// The MCAP file (default: `logging.mcap`, else
    /// `runs/<config name>-<UTC start>.mcap`); an existing one is refused.
    #[arg(long, value_name = "PATH")]
    pub mcap: Option<PathBuf>,
    /// Replace the MCAP files of an explicit `--mcap` (or `logging.mcap`) that exist.
    #[arg(long)]
    pub overwrite: bool,
    /// Print the run summary as one JSON object (and no status line).
    #[arg(long)]
    pub json: bool,
}

/// Runs `hil-daemon run`; the process's exit code.
pub fn run(args: Args) -> anyhow::Result<u8> {
    let Args {
        config,
        iface,
        node_id,
        duration,
        pace,
        mcap,
        overwrite,
        json,
    } = args;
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
