//! `hil-daemon sweep`: a grid of configs run in lockstep and classified.
//!
//! Its reference is `docs/commands/sweep.md`; its flags' doc comments are its `--help`.

use std::path::PathBuf;

use anyhow::Context;
use hil_daemon::run::{self};

use crate::parse_band;

// The flags of `hil-daemon sweep` (the command's about is its variant's doc comment).
#[derive(clap::Args, Debug)]
#[command(after_long_help = "Reference: docs/commands/sweep.md")]
pub struct Args {
    /// The config the grid starts from.
    #[arg(long, value_name = "FILE")]
    pub config: PathBuf,
    /// A swept key and its values: KEY=V1,V2,... or KEY=START:STOP:COUNT; repeat for
    /// more keys (the grid is every combination).
    #[arg(long = "set", value_name = "KEY=LIST", required = true)]
    pub set: Vec<String>,
    /// Runs at once (default: the number of cores).
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u32).range(1..))]
    pub jobs: Option<u32>,
    /// Output directory.
    #[arg(long, value_name = "DIR", default_value = "sweep")]
    pub out: PathBuf,
    /// Simulated seconds per run instead of the config's run.duration_s.
    #[arg(long, value_name = "SECONDS")]
    pub duration: Option<f64>,
    /// Keep each run's MCAPs in DIR/runs/.
    #[arg(long)]
    pub keep_runs: bool,
    /// Settling band as a fraction of the step.
    #[arg(long, value_name = "FRACTION", default_value = "0.02", value_parser = parse_band)]
    pub band: f64,
}

/// Runs `hil-daemon sweep`; the process's exit code.
pub fn run(args: Args) -> anyhow::Result<u8> {
    let Args {
        config,
        set,
        jobs,
        out,
        duration,
        keep_runs,
        band,
    } = args;
    use hil_workbench::sweep;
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
