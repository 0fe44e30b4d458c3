//! `hil-daemon design`: the gains of a config and their stability per partition; `--certify` and
//! `--synthesize` with the `lmi` feature.
//!
//! Its reference is `docs/commands/design.md`; its flags' doc comments are its `--help`.

use std::path::PathBuf;

use anyhow::Context;
use hil_daemon::Config;
use hil_daemon::design::{self, DesignKind};
use plant_model::Partition;

// The flags of `hil-daemon design` (the command's about is its variant's doc comment).
#[derive(clap::Args, Debug)]
#[command(after_long_help = "Reference: docs/commands/design.md")]
pub struct Args {
    /// The config file (TOML).
    #[arg(long, value_name = "FILE")]
    pub config: PathBuf,
    /// Design for this partition instead of the config's: BM-low, BM-high, CM-low, CM-high.
    #[arg(long, value_name = "NAME")]
    pub partition: Option<Partition>,
    /// The discrete, delay-aware design at the config's cycle period.
    #[arg(long)]
    pub discrete: bool,
    /// Search a common quadratic Lyapunov function for the four partitions' closed loops
    /// of the config's gains, continuous and as sampled (needs the `lmi` feature).
    #[arg(long, conflicts_with_all = ["synthesize", "partition", "discrete"])]
    pub certify: bool,
    /// Synthesise gains with a common Lyapunov function for all four sampled, delayed
    /// partitions, a guaranteed cost and the drive's torque bound (needs `lmi`).
    #[arg(long, conflicts_with_all = ["partition", "discrete"])]
    pub synthesize: bool,
    /// The cycle period to synthesise for \[us\] (default: the config's `cycle.period_us`).
    #[arg(long, value_name = "US", requires = "synthesize",
          value_parser = clap::value_parser!(u32).range(1..))]
    pub period: Option<u32>,
    /// Write the synthesised gains as a config: the given one with these gains and period.
    /// An existing file is refused.
    #[arg(long, value_name = "FILE", requires = "synthesize")]
    pub write_config: Option<PathBuf>,
    /// Print one JSON object instead of the table.
    #[arg(long)]
    pub json: bool,
}

/// Runs `hil-daemon design`; the process's exit code.
pub fn run(args: Args) -> anyhow::Result<u8> {
    let Args {
        config,
        partition,
        discrete,
        certify,
        synthesize,
        period,
        write_config,
        json,
    } = args;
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
        let gains = hil_daemon::run::gains_of(cfg)?;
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
