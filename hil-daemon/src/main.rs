//! `hil-daemon`: the command line.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, Subcommand};
use hil_daemon::Config;
use hil_daemon::design::{self, DesignKind};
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
        /// Print one JSON object instead of the table.
        #[arg(long)]
        json: bool,
    },
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("hil-daemon: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Design {
            config,
            partition,
            discrete,
            json,
        } => {
            let cfg = Config::load(&config)?;
            let report = design_report(&cfg, partition, discrete)?;
            if json {
                println!(
                    "{}",
                    serde_json::to_string_pretty(&report).context("serialising the report")?
                );
            } else {
                print!("{}", design::render(&report));
            }
            Ok(())
        }
    }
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
