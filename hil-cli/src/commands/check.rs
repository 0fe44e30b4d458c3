//! `hil-daemon check`: offline, whether the drive of an EDS can run a config, and the bus load.
//!
//! Its reference is `docs/commands/check.md`; its flags' doc comments are its `--help`.

use std::path::PathBuf;

use anyhow::Context;
use hil_daemon::Config;

// The flags of `hil-daemon check` (the command's about is its variant's doc comment).
#[derive(clap::Args, Debug)]
#[command(after_long_help = "Reference: docs/commands/check.md")]
pub struct Args {
    /// The config file (TOML).
    #[arg(long, value_name = "FILE")]
    pub config: PathBuf,
    /// The drive's EDS (or DCF), from its maker.
    #[arg(long, value_name = "DRIVE.eds")]
    pub eds: PathBuf,
    /// The config of another axis's daemon on the same bus (repeat for each): its load
    /// added, and the axes' setup checked together.
    #[arg(long, value_name = "FILE")]
    pub beside: Vec<PathBuf>,
    /// Print one JSON object instead of the report.
    #[arg(long)]
    pub json: bool,
}

/// Runs `hil-daemon check`; the process's exit code.
pub fn run(args: Args) -> anyhow::Result<u8> {
    let Args {
        config,
        eds,
        beside,
        json,
    } = args;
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
