//! `hil-daemon rt-check`: what the host offers the cycle thread, with the fix for what is missing.
//!
//! Its reference is `docs/commands/rt-check.md`; its flags' doc comments are its `--help`.

// The flags of `hil-daemon rt-check` (the command's about is its variant's doc comment).
#[derive(clap::Args, Debug)]
#[command(after_long_help = "Reference: docs/commands/rt-check.md")]
pub struct Args {
    /// The SCHED_FIFO priority to try (the config's cycle.priority).
    #[arg(long, value_name = "PRIORITY", default_value = "80", value_parser = clap::value_parser!(i32).range(1..=99))]
    pub priority: i32,
    /// Print JSON instead of the report.
    #[arg(long)]
    pub json: bool,
}

/// Runs `hil-daemon rt-check`; the process's exit code.
pub fn run(args: Args) -> anyhow::Result<u8> {
    let Args { priority, json } = args;
    let r = hil_daemon::rt_check::check(priority);
    if json {
        println!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        print!("{}", hil_daemon::rt_check::render(&r));
    }
    Ok(0)
}
