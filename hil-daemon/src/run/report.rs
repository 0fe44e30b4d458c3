//! The run's report: what it did, the status line while it runs, and the summary printed.

use super::*;

/// The run's result, as `--json` prints it.
#[derive(Clone, Debug, Serialize)]
pub struct RunReport {
    /// What the cycle did, its fields at the report's top level (`cycles`, `stop_cause`,
    /// `timing_us`, ...); a report reads them as its own ([`std::ops::Deref`]).
    #[serde(flatten)]
    pub cycle: CycleSummary,
    /// What the interface check found (a real interface: its bit rate, state,
    /// restart-ms; vcan: that the bit rate was not checked); `null` in-process.
    pub interface: Option<can_protocol::bus::interface::InterfaceReport>,
    /// On an interface: frames the daemon's sockets read without the kernel's arrival
    /// stamp and so stamped when read, whose SYNC-to-feedback time is a read time, not an
    /// arrival time. The few that arrive before the kernel's stamping is on, at the start;
    /// a count that grows through the run means the kernel does not stamp this interface's
    /// frames. `null` in-process.
    pub frames_stamped_on_read: Option<u64>,
    /// The gains used.
    pub gains: Gains,
    /// The MCAP file (with `logging.max_file_mb`/`max_file_s`, the base name of its
    /// segments: `mcap_files` lists them).
    pub mcap: PathBuf,
    /// The files the daemon's log was written to, in order (the kept segments).
    pub mcap_files: Vec<PathBuf>,
    /// Messages written to it.
    pub mcap_messages: u64,
    /// Records dropped because the log channel was full.
    pub mcap_dropped: u64,
    /// Records lost because a log had failed (both logs).
    pub mcap_lost: u64,
    /// The embedded emulator's MCAP (plant truth), when the emulator ran in-process.
    pub emulator_mcap: Option<PathBuf>,
    /// The files of the embedded emulator's log, in order.
    pub emulator_mcap_files: Vec<PathBuf>,
    /// The first write error of either log (a full disk, a removed device), naming the
    /// file; `null` when both were written whole.
    pub log_error: Option<String>,
    /// Wall time from the first cycle to both MCAPs written whole, the safe stop and the
    /// writers' backlog included \[s\]: what a run costs whoever waits for its records.
    /// The cycle loop can end with records still queued, so with records this is the
    /// figure a speed is measured by.
    pub logs_finished_wall_s: f64,
    /// Plant time the run covered in virtual time \[s\]: cycles x period, for `asap` and
    /// `lockstep` runs of an emulated drive on its `sync` clock; `null` otherwise (in
    /// realtime, or on a real drive, plant time is the wall's). Over
    /// `logs_finished_wall_s`, the run's speed.
    pub simulated_s: Option<f64>,
    /// CPU time used \[s\].
    pub cpu_s: CpuTimes,
    /// Time a hypervisor took from each CPU during the run, bring-up and stop included
    /// \[ms\] (/proc/stat's steal; zero on bare metal): on a virtual machine, where late
    /// cycles come from.
    pub steal_ms: Vec<f64>,
    /// What the bring-up found and did: identity, device type, supported modes, the
    /// writes, fallbacks and warnings, the scale factors.
    pub drive: DriveInfo,
    /// The process exit code.
    pub exit_code: u8,
}

impl std::ops::Deref for RunReport {
    type Target = CycleSummary;

    fn deref(&self) -> &CycleSummary {
        &self.cycle
    }
}

/// CPU time (user + system) of a run \[s\].
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct CpuTimes {
    /// The cycle thread, from its first cycle to the end of the safe stop.
    pub cycle_thread: f64,
    /// The embedded emulator's thread (none on a real bus).
    pub emulator_thread: Option<f64>,
    /// The whole process, start to end (bring-up, supervision and MCAP writers included).
    pub process: f64,
}

pub(super) fn draw_status(s: &Shared, started: Instant) {
    use std::sync::atomic::Ordering::Relaxed;
    let sw = s.statusword.load(Relaxed) as u16;
    let state =
        State::from_statusword(sw).map_or_else(|| format!("0x{sw:04X}"), |st| st.to_string());
    let (r, q, t) = (
        Shared::f64(&s.reference_bits),
        Shared::f64(&s.position_bits),
        Shared::f64(&s.torque_bits),
    );
    let mut out = std::io::stdout().lock();
    let _ = write!(
        out,
        "\r{:7.2} s  cycle {:>7}  ref {:+.4}  pos {:+.4}  err {:+.5} rad  tau {:+7.3} Nm  {}  missed {} overruns {}   ",
        started.elapsed().as_secs_f64(),
        s.cycles.load(Relaxed),
        r,
        q,
        r - q,
        t,
        state,
        s.missed.load(Relaxed),
        s.overruns.load(Relaxed),
    );
    let _ = out.flush();
}

/// The summary's line for [`RunReport::frames_stamped_on_read`]; none for none.
pub(super) fn stamped_on_read_line(n: Option<u64>) -> Option<String> {
    n.filter(|&n| n > 0).map(|n| {
        format!(
            "frames stamped on read {n}: they came without the kernel's arrival stamp, so their times are when they were read\n"
        )
    })
}

/// The human-readable summary.
pub fn render(r: &RunReport) -> String {
    let t = &r.timing_us;
    let row = |name: &str, s: &cycle::Stats| match s.figures() {
        Some((min, p50, p99, max)) => format!(
            "  {name:<17} min {min:>9.1}  p50 {p50:>9.1}  p99 {p99:>9.1}  max {max:>9.1}  (n = {})\n",
            s.count
        ),
        None => format!("  {name:<17} none (n = 0)\n"),
    };
    let mut s = format!(
        "stop cause: {} (drive {} the stop; final state {}, from its {})\ncycles {}, missed feedback {}, overruns {}, rejected frames {}, frames refused by a full transmit queue {} (in {} cycles)\nfinal error {:+.6} rad\ngains K_P {:.4} K_V {:.4} K_I {:.4} K_U {:.4}\ntiming [us]:\n",
        r.stop_cause.name(),
        if r.stop_confirmed {
            "confirmed"
        } else {
            "did NOT confirm"
        },
        r.final_state
            .map_or_else(|| "unknown".to_owned(), |s| s.to_string()),
        match r.final_state_from {
            "sdo" => "statusword read by SDO (the PDOs had stopped)",
            "tpdo" => "last TPDO",
            _ => "silence: no PDO, no SDO answer",
        },
        r.cycles,
        r.missed_feedback,
        r.overruns,
        r.rejected_frames,
        r.tx_dropped_frames,
        r.tx_queue_full_cycles,
        r.final_error_rad,
        r.gains.kp,
        r.gains.kv,
        r.gains.ki,
        r.gains.ku,
    );
    s.push_str(&row("wake latency", &t.wake_latency));
    s.push_str(&row("SYNC to feedback", &t.sync_to_feedback));
    s.push_str(&row("compute", &t.compute));
    s.extend(cycle::late_syncs_line(r.late_syncs));
    s.extend(stamped_on_read_line(r.frames_stamped_on_read));
    host_lines(r, &mut s);
    s
}

/// The summary's lines on the host and the logs: steal, speed, the MCAP, a log error.
fn host_lines(r: &RunReport, s: &mut String) {
    if r.steal_ms.iter().any(|&ms| ms > 0.0) {
        let per_cpu: Vec<String> = r
            .steal_ms
            .iter()
            .enumerate()
            .map(|(k, ms)| format!("cpu{k} {ms:.0} ms"))
            .collect();
        s.push_str(&format!(
            "host steal: {} (a hypervisor ran other work on these CPUs: late cycles follow)\n",
            per_cpu.join(", ")
        ));
    }
    if let Some(sim) = r.simulated_s {
        s.push_str(&format!(
            "speed: {sim:.3} s simulated in {:.3} s to the MCAPs finished: {:.0}x real time\n",
            r.logs_finished_wall_s,
            sim / r.logs_finished_wall_s
        ));
    }
    s.push_str(&format!(
        "MCAP {} ({} messages, {} dropped{})\n",
        r.mcap.display(),
        r.mcap_messages,
        r.mcap_dropped,
        match r.mcap_files.len() {
            0 | 1 => String::new(),
            n => format!(
                "; {n} segments, {} to {}",
                r.mcap_files[0].display(),
                r.mcap_files[n - 1].display()
            ),
        }
    ));
    if let Some(e) = &r.log_error {
        s.push_str(&format!(
            "LOG FAILED: {e} ({} records lost after it)\n",
            r.mcap_lost
        ));
    }
}

/// What the run's end leaves for the report beside the cycle's summary.
pub(super) struct Finished {
    pub(super) log: LogSummary,
    pub(super) logs_finished: Instant,
    pub(super) ended: Ended,
    pub(super) emulator_cpu: Option<f64>,
    pub(super) steal_before: Vec<u64>,
    /// The first log error, the daemon's or the emulator's.
    pub(super) log_error: Option<String>,
    pub(super) gains: Gains,
    pub(super) mcap_path: PathBuf,
}

/// The report of a run that the cycle ended.
pub(super) fn report(
    cfg: &Config,
    summary: CycleSummary,
    drive: DriveInfo,
    f: Finished,
) -> RunReport {
    // An unconfirmed stop is a failure whatever the cause.
    let exit_code = if summary.stop_confirmed {
        summary.stop_cause.exit_code()
    } else {
        1
    };
    let emulator_log = f.ended.emulator_log.as_ref();
    RunReport {
        interface: f.ended.interface,
        frames_stamped_on_read: f.ended.stamped_on_read.as_ref().map(|c| c.get()),
        gains: f.gains,
        mcap: f.mcap_path,
        mcap_files: f.log.files,
        mcap_messages: f.log.messages,
        mcap_dropped: f.log.dropped,
        mcap_lost: f.log.lost + emulator_log.map_or(0, |s| s.lost),
        emulator_mcap: f.ended.emulator_mcap,
        emulator_mcap_files: f.ended.emulator_log.map(|s| s.files).unwrap_or_default(),
        log_error: f.log_error,
        logs_finished_wall_s: f
            .logs_finished
            .saturating_duration_since(summary.loop_started)
            .as_secs_f64(),
        simulated_s: (cfg.cycle.pace != Pace::Realtime
            && cfg.bus.iface.is_none()
            && cfg.emulator.virtual_time())
        .then(|| summary.cycles as f64 * cfg.cycle.period_s()),
        cpu_s: CpuTimes {
            cycle_thread: summary.cycle_cpu_s,
            emulator_thread: f.emulator_cpu,
            process: hil_log::process::process_cpu_s(),
        },
        steal_ms: crate::rt_check::steal_ms_since(&f.steal_before),
        drive,
        exit_code,
        cycle: summary,
    }
}
