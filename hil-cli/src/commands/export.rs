//! `hil-daemon export`: a run's records as CSV with SI units.
//!
//! Its reference is `docs/commands/export.md`; its flags' doc comments are its `--help`.

use std::path::PathBuf;

use anyhow::Context;
use hil_daemon::run::{self};

use crate::stopped;

// The flags of `hil-daemon export` (the command's about is its variant's doc comment).
#[derive(clap::Args, Debug)]
#[command(after_long_help = "Reference: docs/commands/export.md")]
pub struct Args {
    /// The daemon's MCAP of the run (of a rotated log, its base name).
    #[arg(value_name = "RUN.mcap")]
    pub run: PathBuf,
    /// The emulator's MCAP of the same run (the plant's truth).
    #[arg(value_name = "EMULATOR.mcap")]
    pub emulator: Option<PathBuf>,
    /// The directory to write the CSV files into (created if missing).
    #[arg(long, value_name = "DIR")]
    pub csv: PathBuf,
    /// Print what was written as one JSON object.
    #[arg(long)]
    pub json: bool,
}

/// Runs `hil-daemon export`; the process's exit code.
pub fn run(args: Args) -> anyhow::Result<u8> {
    let Args {
        run,
        emulator,
        csv,
        json,
    } = args;
    run::watch_signals().context("SIGINT and SIGTERM handlers")?;
    let e = match hil_workbench::export::export(&run, emulator.as_deref(), &csv) {
        Ok(e) => e,
        Err(e @ hil_workbench::export::ExportError::Interrupted(cause)) => {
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
