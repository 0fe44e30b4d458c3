//! `hil-daemon recover`: a log cut short rewritten as a complete MCAP.
//!
//! Its reference is `docs/commands/recover.md`; its flags' doc comments are its `--help`.

use std::path::PathBuf;

use anyhow::Context;
use hil_daemon::run::{self};

use crate::stopped;

// The flags of `hil-daemon recover` (the command's about is its variant's doc comment).
#[derive(clap::Args, Debug)]
#[command(after_long_help = "Reference: docs/commands/recover.md")]
pub struct Args {
    /// The log that ends early.
    #[arg(value_name = "RUN.mcap")]
    pub run: PathBuf,
    /// The complete file to write (default: RUN-recovered.mcap beside it); never over
    /// an existing file.
    #[arg(short = 'o', long = "output", value_name = "OUT.mcap")]
    pub output: Option<PathBuf>,
    /// Print what was written as one JSON object.
    #[arg(long)]
    pub json: bool,
}

/// Runs `hil-daemon recover`; the process's exit code.
pub fn run(args: Args) -> anyhow::Result<u8> {
    let Args { run, output, json } = args;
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
