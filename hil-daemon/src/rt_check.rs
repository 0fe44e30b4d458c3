//! `hil-daemon rt-check`: what this machine offers the cycle thread, found by trying (a
//! SCHED_FIFO thread, mlockall) and by reading the kernel's own reports, with what to do
//! where something is missing.

use serde::Serialize;

/// One finding.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Finding {
    /// What was checked.
    pub item: &'static str,
    /// It is as a bench PC needs it.
    pub ok: bool,
    /// What was found.
    pub found: String,
    /// What to do when it is not ok.
    pub fix: Option<String>,
}

/// The whole report.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Report {
    /// Each check.
    pub findings: Vec<Finding>,
}

fn read(path: &str) -> Option<String> {
    std::fs::read_to_string(path)
        .ok()
        .map(|s| s.trim().to_owned())
}

/// Can a thread of this process switch to SCHED_FIFO at `priority`? (Tried on a thread of
/// its own, which then ends.)
fn sched_fifo(priority: i32) -> Result<(), String> {
    std::thread::spawn(move || {
        let param = libc::sched_param {
            sched_priority: priority,
        };
        // SAFETY: a valid sched_param for the calling thread (pid 0).
        if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } == 0 {
            Ok(())
        } else {
            Err(std::io::Error::last_os_error().to_string())
        }
    })
    .join()
    .unwrap_or_else(|_| Err("the probe thread panicked".into()))
}

fn rlimit(resource: libc::__rlimit_resource_t) -> Option<u64> {
    let mut r = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: getrlimit fills the struct it is given.
    (unsafe { libc::getrlimit(resource, &mut r) } == 0).then_some(r.rlim_cur)
}

fn limit_text(v: Option<u64>) -> String {
    match v {
        Some(libc::RLIM_INFINITY) => "unlimited".into(),
        Some(n) => n.to_string(),
        None => "unknown".into(),
    }
}

/// Runs the checks for a cycle thread at `priority`.
pub fn check(priority: i32) -> Report {
    let mut f = Vec::new();
    let fifo = sched_fifo(priority);
    f.push(Finding {
        item: "SCHED_FIFO",
        ok: fifo.is_ok(),
        found: match &fifo {
            Ok(()) => format!("allowed at priority {priority} (RLIMIT_RTPRIO {})", limit_text(rlimit(libc::RLIMIT_RTPRIO))),
            Err(e) => format!("refused at priority {priority}: {e} (RLIMIT_RTPRIO {})", limit_text(rlimit(libc::RLIMIT_RTPRIO))),
        },
        fix: fifo.is_err().then(|| {
            "run as root, or give the binary CAP_SYS_NICE (setcap cap_sys_nice+ep), or LimitRTPRIO=99 in its systemd unit (configs/systemd/hil-daemon@.service)".into()
        }),
    });
    let memlock = rlimit(libc::RLIMIT_MEMLOCK);
    // SAFETY: mlockall/munlockall take flags only; the probe unlocks at once.
    let locked = unsafe { libc::mlockall(libc::MCL_CURRENT) } == 0;
    if locked {
        // SAFETY: as above.
        unsafe { libc::munlockall() };
    }
    f.push(Finding {
        item: "mlockall",
        ok: locked,
        found: format!(
            "{} (RLIMIT_MEMLOCK {})",
            if locked { "allowed" } else { "refused" },
            limit_text(memlock)
        ),
        fix: (!locked).then(|| {
            "CAP_IPC_LOCK, or LimitMEMLOCK=infinity in the systemd unit, or `ulimit -l unlimited`".into()
        }),
    });
    let rt = read("/sys/kernel/realtime").is_some_and(|v| v == "1");
    let version = read("/proc/sys/kernel/version").unwrap_or_default();
    let preempt_rt = rt || version.contains("PREEMPT_RT");
    f.push(Finding {
        item: "PREEMPT_RT kernel",
        ok: preempt_rt,
        found: if version.is_empty() {
            "unknown".into()
        } else {
            version.clone()
        },
        fix: (!preempt_rt).then(|| {
            "a PREEMPT_RT kernel (Debian: linux-image-rt-amd64) bounds the wake-up latency; without it expect occasional stalls of milliseconds".into()
        }),
    });
    let isolated = read("/sys/devices/system/cpu/isolated").unwrap_or_default();
    let cpus = std::thread::available_parallelism().map_or(1, |n| n.get());
    f.push(Finding {
        item: "isolated CPUs",
        ok: !isolated.is_empty(),
        found: if isolated.is_empty() {
            format!("none ({cpus} CPUs)")
        } else {
            format!("{isolated} (of {cpus}); nohz_full {}", read("/sys/devices/system/cpu/nohz_full").unwrap_or_else(|| "none".into()))
        },
        fix: isolated.is_empty().then(|| {
            format!(
                "boot with isolcpus={} nohz_full={} and set cycle.cpu = {} so only the cycle thread runs there",
                cpus - 1,
                cpus - 1,
                cpus - 1
            )
        }),
    });
    // SAFETY: PR_GET_TIMERSLACK takes no argument and returns this thread's slack [ns].
    let slack = unsafe { libc::prctl(libc::PR_GET_TIMERSLACK, 0, 0, 0, 0) };
    f.push(Finding {
        item: "timer slack",
        ok: true,
        found: format!("{slack} ns for normal threads (the cycle thread sets 1 ns; SCHED_FIFO threads have none)"),
        fix: None,
    });
    Report { findings: f }
}

/// The report as text.
pub fn render(r: &Report) -> String {
    let mut s = String::new();
    for f in &r.findings {
        s.push_str(&format!(
            "{:<18} {:<4} {}\n",
            f.item,
            if f.ok { "ok" } else { "NO" },
            f.found
        ));
        if let Some(fix) = &f.fix {
            s.push_str(&format!("{:<18}      fix: {fix}\n", ""));
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_item_is_reported_and_what_is_missing_says_how_to_get_it() {
        let r = check(10);
        let items: Vec<&str> = r.findings.iter().map(|f| f.item).collect();
        assert_eq!(
            items,
            [
                "SCHED_FIFO",
                "mlockall",
                "PREEMPT_RT kernel",
                "isolated CPUs",
                "timer slack"
            ]
        );
        for f in &r.findings {
            assert_eq!(f.fix.is_some(), !f.ok, "{f:?}");
        }
        let text = render(&r);
        assert!(text.lines().count() >= 5, "{text}");
    }
}
