//! `plant-emulator`: the emulated CiA 402 drive on a SocketCAN interface.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use anyhow::Context;
use can_protocol::bus::SocketCanBus;
use clap::Parser;
use hil_log::{LogClock, McapLog};
use plant_emulator::drive::objects;
use plant_emulator::record::{self, EmulatorRecord};
use plant_emulator::runner;
use plant_emulator::{Clock, Drive, EmulatorFile};

/// An emulated CiA 402 servo drive with the seed paper's geared load, on a CAN interface.
#[derive(Parser, Debug)]
#[command(
    name = "plant-emulator",
    version,
    about,
    after_long_help = "Reference: docs/commands/plant-emulator.md"
)]
struct Cli {
    /// The config file (TOML); `[plant]`, `[drive]` and `[emulator]` are read.
    #[arg(long, value_name = "FILE")]
    config: PathBuf,
    /// Be the drive of this EDS or DCF (overrides `emulator.eds`).
    #[arg(long, value_name = "FILE")]
    eds: Option<PathBuf>,
    /// Write the drive's object dictionary as an EDS to FILE and exit (no interface).
    #[arg(long, value_name = "FILE")]
    export_eds: Option<PathBuf>,
    /// The SocketCAN interface.
    #[arg(long, value_name = "IFACE", default_value = "vcan0")]
    iface: String,
    /// CANopen node id (overrides `drive.node_id`).
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u8).range(1..=127))]
    node_id: Option<u8>,
    /// Plant clock: `sync` (each SYNC advances one period) or `wall` (monotonic clock).
    #[arg(long, value_name = "CLOCK")]
    clock: Option<Clock>,
    /// Write plant truth, drive events and every frame to this MCAP file (split into
    /// `PATH.000.mcap`, ... by `logging.max_file_mb`/`max_file_s`).
    #[arg(long, value_name = "PATH")]
    mcap: Option<PathBuf>,
    /// Replace an MCAP that exists at `--mcap` (otherwise refused: another run's log).
    #[arg(long)]
    overwrite: bool,
}

fn main() -> ExitCode {
    hil_log::process::survive_file_size_limit();
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!(
                "plant-emulator: error: {}",
                hil_log::process::error_line(e.as_ref())
            );
            ExitCode::FAILURE
        }
    }
}

/// The emulated drive from the config, on the interface, until SIGINT or SIGTERM.
fn run(cli: Cli) -> anyhow::Result<()> {
    let (text, file) = load(&cli)?;
    let node = can_protocol::NodeId::new(file.drive.node_id)
        .map_err(|_| anyhow::anyhow!("drive.node_id = {}: not 1..=127", file.drive.node_id))?;
    // The drive is built before any output: a bad `[emulator.values]` key leaves nothing.
    let mut drive = Drive::new(
        file.plant,
        file.drive,
        file.emulator.clone(),
        file.period_us,
    );
    let report = drive.build_report().clone();
    if let Some(bad) = report.bad_values.first() {
        anyhow::bail!("config {}: {bad}", cli.config.display());
    }
    if let Some(out) = &cli.export_eds {
        return export_eds(&drive, &file, node, out);
    }
    note_unvalued(&report.without_value);
    init_tracing();
    // Open the interface before creating any output, so a bad interface leaves nothing.
    let bus = SocketCanBus::open(&cli.iface)?;
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, Arc::clone(&stop))
            .context("installing signal handlers")?;
    }
    let log = match &cli.mcap {
        Some(p) => Some(open_log(&cli, p, &file, &text)?),
        None => None,
    };
    say_start(&cli, &file);
    let sender = log
        .as_ref()
        .map(|l| record::keeping(l.sender(), file.log_frames, file.log_plant_events));
    let result = runner::serve(&bus, &mut drive, sender.as_ref(), &LogClock::new(), &stop);
    drop(sender);
    if let Some(log) = log {
        finish_log(log)?;
    }
    let stats = drive.stats();
    eprintln!(
        "plant-emulator: {} SYNCs, {} RPDOs ({} wrong length, {} overwritten), final state {}; {} frames stamped on read (without the kernel's arrival stamp: their times are when they were read)",
        stats.syncs,
        stats.rpdos,
        stats.rpdo_bad_length,
        stats.rpdo_overwrites,
        drive.state(),
        bus.stamped_on_read().get()
    );
    result.map_err(Into::into)
}

/// The config's text and the emulator's file from it, with the command line's overrides
/// and its EDS loaded (warnings said).
fn load(cli: &Cli) -> anyhow::Result<(String, EmulatorFile)> {
    let text = std::fs::read_to_string(&cli.config)
        .with_context(|| format!("cannot read config {}", cli.config.display()))?;
    let mut file = EmulatorFile::parse(&text)
        .map_err(|e| anyhow::anyhow!("config {}: {e}", cli.config.display()))?;
    if let Some(n) = cli.node_id {
        file.drive.node_id = n;
    }
    if let Some(c) = cli.clock {
        file.emulator.clock = c;
    }
    if let Some(eds) = &cli.eds {
        // Relative to the working directory, as any command-line path.
        file.emulator.eds = Some(std::path::absolute(eds).unwrap_or_else(|_| eds.clone()));
    }
    let base = cli
        .config
        .parent()
        .map(std::path::Path::to_path_buf)
        .unwrap_or_default();
    for w in file.emulator.load_eds(&base).map_err(anyhow::Error::msg)? {
        eprintln!("plant-emulator: warning: {w}");
    }
    Ok((text, file))
}

/// `--export-eds`: the drive's object dictionary written as an EDS.
fn export_eds(
    drive: &Drive,
    file: &EmulatorFile,
    node: can_protocol::NodeId,
    out: &std::path::Path,
) -> anyhow::Result<()> {
    let device = file
        .emulator
        .eds_loaded
        .as_ref()
        .map_or_else(objects::builtin_device_info, |e| e.device_info.clone());
    let info = can_protocol::eds::WriteInfo {
        description: format!("{} (emulated by plant-emulator)", device.product_name),
        created_by: concat!("plant-emulator ", env!("CARGO_PKG_VERSION")).into(),
        device,
        node,
    };
    std::fs::write(out, can_protocol::eds::write_eds(drive.dictionary(), &info))
        .with_context(|| format!("cannot write {}", out.display()))?;
    eprintln!(
        "plant-emulator: wrote the EDS of node {} ({} objects) to {}",
        node,
        drive.dictionary().indices().len(),
        out.display()
    );
    Ok(())
}

/// Says which of the objects a master reads at bring-up the EDS gave no value (they read
/// 0); the EDS's other gaps (process data) are 0 too, unsaid.
fn note_unvalued(without_value: &[(u16, u8)]) {
    let noted: Vec<String> = without_value
        .iter()
        .filter(|(i, _)| matches!(i, 0x1000 | 0x1018 | 0x6072 | 0x6076 | 0x60A9 | 0x6502))
        .map(|(i, s)| format!("0x{i:04X}:{s:02X}"))
        .collect();
    if !noted.is_empty() {
        eprintln!(
            "plant-emulator: note: the EDS gives no value for {}: they read 0 (set them in [emulator.values])",
            noted.join(", ")
        );
    }
}

/// Log lines on stderr, `RUST_LOG` or info.
fn init_tracing() {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .init();
}

/// The emulator's MCAP at `path` (never over another run's log by accident), begun with
/// its config and versions.
fn open_log(
    cli: &Cli,
    path: &std::path::Path,
    file: &EmulatorFile,
    text: &str,
) -> anyhow::Result<McapLog<EmulatorRecord>> {
    if let Some(f) = hil_log::existing_file(path)
        && !cli.overwrite
    {
        anyhow::bail!(
            "{} exists (another run's log?): pass --overwrite to replace it, or give another --mcap",
            f.display()
        );
    }
    let log = McapLog::<EmulatorRecord>::create_with(
        path,
        record::channels(),
        1 << 16,
        file.log_rotation,
        file.log_compression,
    )?;
    log.metadata(
        "config",
        BTreeMap::from([
            ("path".to_owned(), cli.config.display().to_string()),
            ("toml".to_owned(), text.to_owned()),
        ]),
    );
    log.metadata(
        "versions",
        BTreeMap::from([
            (
                "plant-emulator".to_owned(),
                env!("CARGO_PKG_VERSION").to_owned(),
            ),
            ("iface".to_owned(), cli.iface.clone()),
        ]),
    );
    Ok(log)
}

/// The start line: node, interface, clock, period, dictionary.
fn say_start(cli: &Cli, file: &EmulatorFile) {
    eprintln!(
        "plant-emulator: node {} on {} ({:?} clock, period {} us, {})",
        file.drive.node_id,
        cli.iface,
        file.emulator.clock,
        file.period_us,
        file.emulator
            .eds
            .as_ref()
            .map_or("built-in dictionary".to_owned(), |p| format!(
                "EDS {}",
                p.display()
            ))
    );
}

/// The MCAP finished, and what it holds said.
fn finish_log(log: McapLog<EmulatorRecord>) -> anyhow::Result<()> {
    let s = log.finish()?;
    eprintln!(
        "plant-emulator: MCAP {} messages ({} dropped), {} bytes{}",
        s.messages,
        s.dropped,
        s.bytes,
        if s.files.len() > 1 {
            format!(" in {} segments", s.files.len())
        } else {
            String::new()
        }
    );
    if let Some(e) = &s.error {
        // The drive went on (a drive has no log to fail): only the record is short.
        eprintln!(
            "plant-emulator: error: {e}: the MCAP holds what was written before it ({} records lost)",
            s.lost
        );
    }
    Ok(())
}
