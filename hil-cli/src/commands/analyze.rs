//! `hil-daemon analyze`: a run's figures of merit and class from its MCAPs, and the paper-style plot.
//!
//! Its reference is `docs/commands/analyze.md`; its flags' doc comments are its `--help`.

use std::path::PathBuf;

use anyhow::Context;

use crate::parse_band;

// The flags of `hil-daemon analyze` (the command's about is its variant's doc comment).
#[derive(clap::Args, Debug)]
#[command(after_long_help = "Reference: docs/commands/analyze.md")]
pub struct Args {
    /// The daemon's MCAP of the run (of a rotated log, its base name: the run report's `mcap`).
    #[arg(value_name = "RUN.mcap")]
    pub run: PathBuf,
    /// The emulator's MCAP of the same run (for the time per partition).
    #[arg(value_name = "EMULATOR.mcap")]
    pub emulator: Option<PathBuf>,
    /// Settling band as a fraction of the step.
    #[arg(long, value_name = "FRACTION", default_value = "0.02", value_parser = parse_band)]
    pub band: f64,
    /// Print one JSON object instead of the report.
    #[arg(long)]
    pub json: bool,
    /// Draw the run like the paper's Figs. 2 and 3 into this PNG.
    #[arg(long, value_name = "OUT.png")]
    pub plot: Option<PathBuf>,
}

/// Runs `hil-daemon analyze`; the process's exit code.
pub fn run(args: Args) -> anyhow::Result<u8> {
    let Args {
        run,
        emulator,
        band,
        json,
        plot,
    } = args;
    let run_name = run.display().to_string();
    if let Some(out) = &plot {
        hil_workbench::plot::check_out(out)?;
    }
    // Each log is read (decompressed, parsed) once, for the analysis and the plot;
    // a rotated log's segments as one.
    let run_back = hil_workbench::analyze::read_path(&run)?;
    let emu_back = emulator
        .as_deref()
        .map(hil_workbench::analyze::read_path)
        .transpose()?;
    let emu_name = emulator
        .as_ref()
        .map(|e| e.display().to_string())
        .unwrap_or_default();
    let a = hil_workbench::analyze::analyze(
        (&run_name, &run_back),
        emu_back.as_ref().map(|e| (emu_name.as_str(), e)),
        hil_workbench::analyze::Options {
            band_fraction: band,
        },
    )?;
    if a.truncated {
        eprintln!(
            "hil-daemon: warning: a log ends early (crash?); analysed up to where it ends (hil-daemon recover rewrites it as a complete file)"
        );
    }
    if let Some(out) = plot {
        let samples = hil_workbench::analyze::samples(&run_name, &run_back)?;
        let truth = emu_back
            .as_ref()
            .map(hil_workbench::analyze::Recorded::truth)
            .unwrap_or_default();
        let title = format!(
            "{}{}",
            run.display(),
            emulator
                .as_ref()
                .map(|e| format!(" + {}", e.display()))
                .unwrap_or_default()
        );
        hil_workbench::plot::plot(&out, &title, samples, &truth)?;
    }
    if json {
        println!(
            "{}",
            serde_json::to_string_pretty(&a).context("serialising the analysis")?
        );
    } else {
        print!("{}", hil_workbench::analyze::render(&a));
    }
    Ok(0)
}
