//! Where a late wake-up's time goes: the daemon (thread plan, SCHED_FIFO 80) and cyclictest
//! at the same policy on the other core, in the same minute, under `perf record` of the
//! kernel's scheduler and timer tracepoints, with each CPU's steal time (time the
//! hypervisor ran something else on it) sampled from `/proc/stat` every 10 ms.
//!
//! Each wake-up from an absolute sleep is split at the kernel's own timestamps:
//! - *timer delay*: the timer's expiry (`hrtimer_start`'s `expires`) to its handler
//!   (`hrtimer_expire_entry`'s `now`): how late the CPU took the timer interrupt. With
//!   the CPU idle in the guest (the interrupt lands in `swapper`), nothing in the guest
//!   was in the way: the interrupt was not delivered (the vCPU was not running);
//! - *wake to run*: `sched_waking` to the `sched_switch` onto the thread: the scheduler's
//!   part, and which task ran just before.
//!
//! Both threads are split the same way, so a stall both see is the machine's.

use std::collections::HashMap;
use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

/// The tracepoints recorded.
const EVENTS: [&str; 4] = [
    "sched:sched_switch",
    "sched:sched_waking",
    "timer:hrtimer_start",
    "timer:hrtimer_expire_entry",
];

/// A wake-up above this is late.
const LATE_NS: i64 = 200_000;

/// One wake-up from a timed sleep, at the kernel's timestamps [ns, CLOCK_MONOTONIC].
#[derive(Clone, Debug)]
struct Wake {
    expires: i64,
    irq: i64,
    wake: i64,
    run: i64,
    cpu: usize,
    /// The task the timer interrupt landed in (`swapper` is the idle task).
    irq_context: String,
    /// The task that ran just before the thread did.
    prev: String,
}

/// A wake-up being assembled: the timer fired, the thread is not running yet.
#[derive(Debug)]
struct Pending {
    expires: i64,
    irq: i64,
    cpu: usize,
    irq_context: String,
    wake: Option<i64>,
}

/// One line of `perf script --ns -F comm,tid,cpu,time,event,trace`.
struct Line<'a> {
    comm: &'a str,
    tid: u32,
    cpu: usize,
    t_ns: i64,
    event: &'a str,
    trace: &'a str,
}

fn parse_line(l: &str) -> Option<Line<'_>> {
    let (head, rest) = l.split_once(" [")?;
    let (comm, tid) = head.trim().rsplit_once(' ')?;
    let (cpu, rest) = rest.split_once("] ")?;
    let (time, rest) = rest.trim_start().split_once(": ")?;
    let (event, trace) = rest.trim_start().split_once(": ")?;
    let (s, ns) = time.split_once('.')?;
    Some(Line {
        comm: comm.trim(),
        tid: tid.parse().ok()?,
        cpu: cpu.parse().ok()?,
        t_ns: s.parse::<i64>().ok()? * 1_000_000_000 + ns.parse::<i64>().ok()?,
        event,
        trace,
    })
}

/// `key=value` in a tracepoint's text (values have no spaces, but for comm fields,
/// which end at the next ` key=`).
fn field<'a>(trace: &'a str, key: &str) -> Option<&'a str> {
    let at = trace
        .match_indices(key)
        .find(|(i, _)| {
            (*i == 0 || trace.as_bytes()[i - 1] == b' ')
                && trace.as_bytes().get(i + key.len()) == Some(&b'=')
        })?
        .0;
    let v = &trace[at + key.len() + 1..];
    Some(v.split(' ').next().unwrap_or(v))
}

/// The wake-ups of every thread named in `comms`, by thread id, from the script's text.
fn wakeups(script: &str, comms: &[&str]) -> HashMap<(String, u32), Vec<Wake>> {
    let mut armed: HashMap<String, (u32, String, i64)> = HashMap::new();
    let mut pending: HashMap<u32, Pending> = HashMap::new();
    let mut out: HashMap<(String, u32), Vec<Wake>> = HashMap::new();
    let mut names: HashMap<u32, String> = HashMap::new();
    for l in script.lines().filter_map(parse_line) {
        match l.event {
            "timer:hrtimer_start"
                if comms.contains(&l.comm)
                    && field(l.trace, "function") == Some("hrtimer_wakeup") =>
            {
                if let (Some(ptr), Some(exp)) = (
                    field(l.trace, "hrtimer"),
                    field(l.trace, "expires").and_then(|e| e.parse().ok()),
                ) {
                    armed.insert(ptr.to_owned(), (l.tid, l.comm.to_owned(), exp));
                    names.insert(l.tid, l.comm.to_owned());
                }
            }
            "timer:hrtimer_expire_entry" => {
                let (Some(ptr), Some(now)) = (
                    field(l.trace, "hrtimer"),
                    field(l.trace, "now").and_then(|n| n.parse().ok()),
                ) else {
                    continue;
                };
                if let Some((tid, _, expires)) = armed.remove(ptr) {
                    pending.insert(
                        tid,
                        Pending {
                            expires,
                            irq: now,
                            cpu: l.cpu,
                            irq_context: l.comm.to_owned(),
                            wake: None,
                        },
                    );
                }
            }
            "sched:sched_waking" => {
                if let Some(p) = field(l.trace, "pid")
                    .and_then(|p| p.parse::<u32>().ok())
                    .and_then(|pid| pending.get_mut(&pid))
                {
                    p.wake.get_or_insert(l.t_ns);
                }
            }
            "sched:sched_switch" => {
                let Some(next) = field(l.trace, "next_pid").and_then(|p| p.parse::<u32>().ok())
                else {
                    continue;
                };
                if pending.get(&next).is_some_and(|p| p.wake.is_some()) {
                    let p = pending.remove(&next).expect("pending");
                    let name = names.get(&next).cloned().unwrap_or_default();
                    out.entry((name, next)).or_default().push(Wake {
                        expires: p.expires,
                        irq: p.irq,
                        wake: p.wake.expect("woken"),
                        run: l.t_ns,
                        cpu: p.cpu,
                        irq_context: p.irq_context,
                        prev: field(l.trace, "prev_comm").unwrap_or("?").to_owned(),
                    });
                }
            }
            _ => {}
        }
    }
    out
}

/// Every CPU's steal time, sampled: (CLOCK_MONOTONIC ns, steal ticks per CPU).
type StealSamples = Vec<(i64, Vec<u64>)>;

fn monotonic_ns() -> i64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: a valid timespec out-pointer and a clock every Linux has.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec * 1_000_000_000 + ts.tv_nsec
}

/// Every CPU's steal time so far, to take differences of.
pub struct Steal(Vec<u64>);

impl Steal {
    /// Now.
    pub fn now() -> Self {
        Self(steal_ticks())
    }

    /// Steal on all CPUs together since `self` \[ms\] (one read of /proc/stat).
    pub fn since_ms_all(&self) -> f64 {
        hil_daemon::rt_check::steal_ms_since(&self.0).iter().sum()
    }

    /// Steal on `cpu` since `self` \[ms\].
    pub fn since_ms(&self, cpu: usize) -> f64 {
        hil_daemon::rt_check::steal_ms_since(&self.0)
            .get(cpu)
            .copied()
            .unwrap_or(0.0)
    }
}

/// One clock tick of /proc/stat \[ns\].
fn tick_ns() -> f64 {
    hil_daemon::rt_check::clock_tick().as_secs_f64() * 1e9
}

/// Every CPU's steal so far [clock ticks].
fn steal_ticks() -> Vec<u64> {
    hil_daemon::rt_check::steal_now()
}

fn pct(v: &mut [i64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_unstable();
    v[((q * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1] as f64 / 1e3
}

/// One thread's row of the table: its late wake-ups, where each went (the timer late on an
/// idle or a busy CPU, or the thread run late), and the steal near them.
fn thread_row(label: &str, cpu: usize, w: &[Wake], steal: &StealSamples, tick_ns: f64) {
    // Steal on `cpu` within 10 ms either side of t: the sample windows that saw it grow.
    let stolen_near = |cpu: usize, t: i64| {
        steal.windows(2).any(|w| {
            w[1].0 >= t - 10_000_000
                && w[0].0 <= t + 10_000_000
                && w[1].1.get(cpu) > w[0].1.get(cpu)
        })
    };
    let late: Vec<&Wake> = w.iter().filter(|w| w.run - w.expires > LATE_NS).collect();
    let timer_late = |w: &&&Wake| (w.irq - w.expires) >= (w.run - w.irq);
    let idle = late
        .iter()
        .filter(timer_late)
        .filter(|w| w.irq_context == "swapper")
        .count();
    let busy = late.iter().filter(timer_late).count() - idle;
    let run_late = late.len() - idle - busy;
    let near = late.iter().filter(|w| stolen_near(w.cpu, w.irq)).count();
    let mut total: Vec<i64> = w.iter().map(|w| w.run - w.expires).collect();
    let mut td: Vec<i64> = w.iter().map(|w| w.irq - w.expires).collect();
    let mut sd: Vec<i64> = w.iter().map(|w| w.run - w.wake).collect();
    let stolen = match (steal.first(), steal.last()) {
        (Some(a), Some(b)) => {
            b.1.get(cpu).copied().unwrap_or(0) as f64 - a.1.get(cpu).copied().unwrap_or(0) as f64
        }
        _ => f64::NAN,
    };
    println!(
        "| {label} (CPU {cpu}) | {} | {:.0} / {:.0} / {:.0} us | {} | {idle} | {busy} | {run_late} | {near} | {:.0} / {:.0} / {:.0} us | {:.0} / {:.0} / {:.0} us | {:.0} ms |",
        w.len(),
        pct(&mut total, 0.5),
        pct(&mut total, 0.99),
        pct(&mut total, 1.0),
        late.len(),
        pct(&mut td, 0.5),
        pct(&mut td, 0.99),
        pct(&mut td, 1.0),
        pct(&mut sd, 0.5),
        pct(&mut sd, 0.99),
        pct(&mut sd, 1.0),
        stolen * tick_ns / 1e6
    );
    let mut before: HashMap<&str, usize> = HashMap::new();
    for w in late.iter().filter(|w| !timer_late(w)) {
        *before.entry(w.prev.as_str()).or_default() += 1;
    }
    if !before.is_empty() {
        let mut b: Vec<_> = before.into_iter().collect();
        b.sort_by_key(|e| std::cmp::Reverse(e.1));
        println!("  {label}, run late: ran just before: {b:?}");
    }
}

/// Runs the daemon (`config`, its threads on `daemon_cpu`) and cyclictest (`ct_cpu`)
/// for `seconds` under perf and prints where their late wake-ups went.
pub fn profile(dir: &Path, config: &Path, seconds: u64, daemon_cpu: usize, ct_cpu: usize) {
    println!(
        "\n## 1d. Where late wake-ups go: perf's scheduler and timer tracepoints, daemon (CPU {daemon_cpu}) and cyclictest (CPU {ct_cpu}) at once, SCHED_FIFO 80, 1 kHz, {seconds} s"
    );
    if Command::new("perf").arg("--version").output().is_err() {
        println!("perf not run: install linux-perf");
        return;
    }
    let data = dir.join("perf.data");
    let stop = Arc::new(AtomicBool::new(false));
    let sampler = {
        let stop = stop.clone();
        std::thread::spawn(move || {
            let mut s: StealSamples = Vec::new();
            while !stop.load(Ordering::Relaxed) {
                s.push((monotonic_ns(), steal_ticks()));
                std::thread::sleep(std::time::Duration::from_millis(10));
            }
            s.push((monotonic_ns(), steal_ticks()));
            s
        })
    };
    let ct = Command::new("cyclictest")
        .args(["-q", "-m", "-p80", "--policy=fifo", "-t1", "-i1000"])
        .arg(format!("-a{ct_cpu}"))
        .arg(format!("-D{seconds}"))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn();
    let Ok(mut ct) = ct else {
        println!("cyclictest not run: install rt-tests");
        return;
    };
    let mut rec = Command::new("perf");
    rec.args(["record", "-q", "-a", "-k", "CLOCK_MONOTONIC", "-o"])
        .arg(&data);
    for e in EVENTS {
        rec.args(["-e", e]);
    }
    rec.arg("--").arg(super::DAEMON);
    let v = super::run_command(
        rec,
        config,
        &dir.join("profile.mcap"),
        "realtime",
        seconds as f64,
    );
    let _ = ct.wait();
    stop.store(true, Ordering::Relaxed);
    let steal = sampler.join().expect("steal sampler");
    let script = Command::new("perf")
        .args([
            "script",
            "--ns",
            "-F",
            "comm,tid,cpu,time,event,trace",
            "-i",
        ])
        .arg(&data)
        .stderr(Stdio::null())
        .output()
        .expect("perf script");
    let script = String::from_utf8_lossy(&script.stdout);
    let all = wakeups(&script, &["hil-cycle", "cyclictest"]);
    let _ = std::fs::remove_file(&data);
    // Per name, the thread that woke most: cyclictest's measuring thread, not its main one.
    let pick = |name: &str| {
        all.iter()
            .filter(|((n, _), _)| n == name)
            .max_by_key(|(_, w)| w.len())
            .map(|(_, w)| w.clone())
            .unwrap_or_default()
    };
    println!(
        "| thread | wake-ups | expiry to running p50 / p99 / max | late > 200 us | timer late, CPU idle | timer late, CPU busy | run late | late near steal | timer delay p50 / p99 / max | wake to run p50 / p99 / max | steal on its CPU |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|");
    let tick_ns = tick_ns();
    for (name, label, cpu) in [
        ("hil-cycle", "daemon cycle thread", daemon_cpu),
        ("cyclictest", "cyclictest", ct_cpu),
    ] {
        thread_row(label, cpu, &pick(name), &steal, tick_ns);
    }
    println!(
        "daemon under perf: missed feedback {}, overruns {}, wake p99 {:.0} us (perf's own recording costs some)",
        v["missed_feedback"],
        v["overruns"],
        super::f(&v["timing_us"]["wake_latency"]["p99"])
    );
}
