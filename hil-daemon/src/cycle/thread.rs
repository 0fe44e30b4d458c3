//! The cycle thread's place on the host: absolute sleeps, SCHED_FIFO, pinning, memory
//! locking, the CPU latency request.

use std::time::Instant;

/// Sleeps to an absolute instant on CLOCK_MONOTONIC (`clock_nanosleep`, TIMER_ABSTIME).
pub(super) struct Sleeper {
    anchor: Instant,
    anchor_ts: libc::timespec,
}

impl Sleeper {
    pub(super) fn new() -> Self {
        let mut ts = libc::timespec {
            tv_sec: 0,
            tv_nsec: 0,
        };
        // SAFETY: clock_gettime writes one timespec into the valid pointer.
        unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
        Self {
            anchor: Instant::now(),
            anchor_ts: ts,
        }
    }

    pub(super) fn sleep_until(&self, t: Instant) {
        let d = t.saturating_duration_since(self.anchor);
        let mut nsec = self.anchor_ts.tv_nsec + d.subsec_nanos() as libc::c_long;
        let mut sec = self.anchor_ts.tv_sec + d.as_secs() as libc::time_t;
        if nsec >= 1_000_000_000 {
            nsec -= 1_000_000_000;
            sec += 1;
        }
        let ts = libc::timespec {
            tv_sec: sec,
            tv_nsec: nsec,
        };
        loop {
            // SAFETY: a valid timespec; a null remainder is allowed with TIMER_ABSTIME.
            let r = unsafe {
                libc::clock_nanosleep(
                    libc::CLOCK_MONOTONIC,
                    libc::TIMER_ABSTIME,
                    &ts,
                    std::ptr::null_mut(),
                )
            };
            if r != libc::EINTR {
                return;
            }
        }
    }
}

pub(super) fn realtime_setup(priority: Option<i32>, lock_memory: bool, cpu: Option<usize>) {
    thread_plan("cycle thread", priority, cpu);
    if lock_memory {
        // SAFETY: mlockall takes flags only.
        let r = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
        if r != 0 {
            tracing::warn!(
                "mlockall failed ({}); memory may be paged",
                std::io::Error::last_os_error()
            );
        }
    }
}

/// The calling thread's place in the thread plan (ARCHITECTURE.md): pinned to `cpu`,
/// SCHED_FIFO at `priority`, 1 ns timer slack; each part that cannot be had is a
/// warning naming `who` and why, and the thread runs on without it.
pub fn thread_plan(who: &str, priority: Option<i32>, cpu: Option<usize>) {
    if let Some(c) = cpu {
        // SAFETY: a zeroed cpu_set_t with one CPU set, for the calling thread (pid 0).
        let r = unsafe {
            let mut set: libc::cpu_set_t = std::mem::zeroed();
            libc::CPU_SET(c, &mut set);
            libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set)
        };
        if r == 0 {
            tracing::info!("{who} pinned to CPU {c}");
        } else {
            tracing::warn!(
                "{who} not pinned to CPU {c} ({})",
                std::io::Error::last_os_error()
            );
        }
    }
    // Timer slack 1 ns for this thread: a SCHED_OTHER thread's absolute sleeps otherwise
    // end up to 50 us late by design (SCHED_FIFO threads get no slack anyway).
    // SAFETY: PR_SET_TIMERSLACK takes an unsigned long and touches only this thread.
    if unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, 1 as libc::c_ulong) } != 0 {
        tracing::warn!("cannot lower the timer slack: wake-ups may be up to 50 us late");
    }
    if let Some(p) = priority {
        let param = libc::sched_param { sched_priority: p };
        // SAFETY: a valid sched_param for the calling thread (pid 0).
        let r = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) };
        if r == 0 {
            tracing::info!("{who} at SCHED_FIFO priority {p}");
        } else {
            tracing::warn!(
                "{who}: SCHED_FIFO priority {p} not set ({}: needs root or CAP_SYS_NICE, or an rtprio limit); running with normal scheduling",
                std::io::Error::last_os_error()
            );
        }
    }
}

/// A CPU latency request held for as long as this lives (PM QoS: the kernel keeps the
/// cores out of idle states slower to leave than the request while the file is open).
#[derive(Debug)]
pub struct CpuLatency {
    _file: std::fs::File,
}

/// Asks for a CPU wake-up latency of at most `us` microseconds (`/dev/cpu_dma_latency`);
/// `None`, with a warning naming why, if the kernel refuses (not root, no such device).
pub fn hold_cpu_latency(us: u32) -> Option<CpuLatency> {
    use std::io::Write;
    let open = std::fs::OpenOptions::new()
        .write(true)
        .open("/dev/cpu_dma_latency");
    let result = open.and_then(|mut f| {
        f.write_all(&(us.min(i32::MAX as u32) as i32).to_ne_bytes())?;
        Ok(f)
    });
    match result {
        Ok(f) => {
            tracing::info!(
                "CPU wake-up latency held at {us} us for the run (/dev/cpu_dma_latency)"
            );
            Some(CpuLatency { _file: f })
        }
        Err(e) => {
            tracing::warn!(
                "cycle.cpu_dma_latency_us = {us} not held ({e}: /dev/cpu_dma_latency needs root); wake-ups may wait for the cores to leave idle states"
            );
            None
        }
    }
}

/// Keeps the calling thread, and every thread it starts from now on, off `cpu` (the cycle
/// thread's core): the tokio side and the MCAP writers. A warning where that is not
/// possible (one core).
pub fn keep_off_cpu(cpu: usize) {
    let n = std::thread::available_parallelism().map_or(1, |n| n.get());
    if n < 2 {
        tracing::warn!(
            "one CPU: the cycle thread shares it with the tokio side and the MCAP writers"
        );
        return;
    }
    // SAFETY: a zeroed cpu_set_t with every CPU but `cpu` set, for the calling thread.
    let r = unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        for c in (0..n).filter(|&c| c != cpu) {
            libc::CPU_SET(c, &mut set);
        }
        libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set)
    };
    if r != 0 {
        tracing::warn!(
            "the tokio side and the MCAP writers not kept off CPU {cpu} ({})",
            std::io::Error::last_os_error()
        );
    }
}
