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

/// How long `rt-check` watches the steal time.
const STEAL_WINDOW: std::time::Duration = std::time::Duration::from_secs(1);

/// The steal column (the 8th value) of each `cpuN` line of /proc/stat [clock ticks]: time
/// a hypervisor ran something else while this CPU had work.
pub fn steal_per_cpu(stat: &str) -> Vec<u64> {
    stat.lines()
        .filter(|l| l.starts_with("cpu") && l.as_bytes().get(3).is_some_and(u8::is_ascii_digit))
        .map(|l| {
            l.split_whitespace()
                .nth(8)
                .and_then(|v| v.parse().ok())
                .unwrap_or(0)
        })
        .collect()
}

/// Every CPU's steal so far [clock ticks]; empty without /proc/stat.
pub fn steal_now() -> Vec<u64> {
    read("/proc/stat").map_or_else(Vec::new, |s| steal_per_cpu(&s))
}

/// Steal per CPU since `before` (from [`steal_now`]) \[ms\].
pub fn steal_ms_since(before: &[u64]) -> Vec<f64> {
    let tick = clock_tick().as_secs_f64() * 1e3;
    steal_now()
        .iter()
        .zip(before)
        .map(|(a, b)| a.saturating_sub(*b) as f64 * tick)
        .collect()
}

/// One /proc/stat clock tick.
pub fn clock_tick() -> std::time::Duration {
    // SAFETY: sysconf has no preconditions.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) };
    std::time::Duration::from_secs_f64(1.0 / if hz > 0 { hz as f64 } else { 100.0 })
}

/// The steal finding from two samples of every CPU's steal `window` apart.
fn steal_finding(
    samples: Option<(Vec<u64>, Vec<u64>)>,
    window: std::time::Duration,
    tick: std::time::Duration,
) -> Finding {
    let Some((before, after)) = samples else {
        return Finding {
            item: "steal time",
            ok: true,
            found: "unknown (no /proc/stat)".into(),
            fix: None,
        };
    };
    let stolen: Vec<std::time::Duration> = after
        .iter()
        .zip(&before)
        .map(|(a, b)| tick * u32::try_from(a.saturating_sub(*b)).unwrap_or(u32::MAX))
        .collect();
    let ok = stolen.iter().all(|d| d.is_zero());
    let per_cpu: Vec<String> = stolen
        .iter()
        .enumerate()
        .map(|(k, d)| format!("cpu{k} {} ms", d.as_millis()))
        .collect();
    Finding {
        item: "steal time",
        ok,
        found: format!(
            "{} in {:.1} s{}",
            per_cpu.join(", "),
            window.as_secs_f64(),
            if ok {
                ""
            } else {
                " (a virtual machine whose host runs other work on its CPUs)"
            }
        ),
        fix: (!ok).then(|| {
            "run on the bench PC itself, or give the VM dedicated host cores: a stolen CPU delays every timer by as long as it is away, and no priority inside the guest helps".into()
        }),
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
    let before = read("/proc/stat").map(|s| steal_per_cpu(&s));
    let started = std::time::Instant::now();
    // The measurement is the interval: steal accrues only while time passes.
    std::thread::sleep(STEAL_WINDOW);
    let after = before.as_ref().map(|_| steal_now());
    f.push(steal_finding(
        before.zip(after),
        started.elapsed(),
        clock_tick(),
    ));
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
                "steal time",
                "timer slack"
            ]
        );
        for f in &r.findings {
            assert_eq!(f.fix.is_some(), !f.ok, "{f:?}");
        }
        let text = render(&r);
        assert!(text.lines().count() >= 6, "{text}");
    }

    #[test]
    fn steal_is_read_per_cpu_and_any_steal_is_a_no_with_its_fix() {
        let stat = |s0: u64, s1: u64| {
            format!(
                "cpu  10 0 20 30 0 0 0 {} 0 0\ncpu0 5 0 10 15 0 0 0 {s0} 0 0\ncpu1 5 0 10 15 0 0 0 {s1} 0 0\nintr 1 2\n",
                s0 + s1
            )
        };
        assert_eq!(steal_per_cpu(&stat(7, 9)), [7, 9]);
        let tick = std::time::Duration::from_millis(10);
        let window = std::time::Duration::from_secs(1);
        let quiet = steal_finding(
            Some((steal_per_cpu(&stat(7, 9)), steal_per_cpu(&stat(7, 9)))),
            window,
            tick,
        );
        assert!(quiet.ok && quiet.fix.is_none(), "{quiet:?}");
        assert_eq!(quiet.found, "cpu0 0 ms, cpu1 0 ms in 1.0 s");
        let stolen = steal_finding(
            Some((steal_per_cpu(&stat(7, 9)), steal_per_cpu(&stat(7, 12)))),
            window,
            tick,
        );
        assert!(!stolen.ok, "{stolen:?}");
        assert!(
            stolen.found.starts_with("cpu0 0 ms, cpu1 30 ms in 1.0 s"),
            "{stolen:?}"
        );
        assert!(
            stolen
                .fix
                .as_deref()
                .is_some_and(|f| f.contains("dedicated host cores"))
        );
    }
}
