//! The cycle thread (DESIGN.md principle 4): absolute deadlines, SYNC, feedback up to a
//! deadline inside the period, the controller, RPDO1; then the safe stop. It allocates
//! nothing in steady state (timing samples are preallocated), never blocks on logging, and
//! never waits past its feedback deadline.

use std::sync::Arc;
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use can_protocol::bus::{Bus, CanFilter, ErrorClass};
use can_protocol::cia402::State;
use can_protocol::cob::{self, NodeId};
use can_protocol::heartbeat::Heartbeat;
use can_protocol::nmt::{NmtCommand, NmtMessage, NmtState};
use can_protocol::sdo::SdoRequest;
use can_protocol::sync::SyncProducer;
use can_protocol::{CanFrame, cob::SYNC};
use hil_log::{LogClock, LogSender};
use serde::Serialize;

use crate::config::{Pace, ReferenceConfig};
use crate::controller::Controller;
use crate::log::{DaemonRecord, Direction, DriveStateRecord, TimingRecord};

mod step;

pub use step::{Absorbed, CycleState, Feedback, Step, Supervision};

/// Allocations by the cycle thread once its first cycle with the drive's feedback is done
/// (the line saying the drive is under control is its last allocation), up to its stop: the
/// cycle path allocates nothing in steady state, and this counts it. The binary's
/// global allocator calls [`alloc_watch::note_allocation`]; without it (the library in
/// tests, a sweep) nothing is counted and the report says `null`.
pub mod alloc_watch {
    use std::cell::Cell;
    use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

    thread_local! {
        static WATCHED: Cell<bool> = const { Cell::new(false) };
    }
    static COUNTING: AtomicBool = AtomicBool::new(false);
    static COUNT: AtomicU64 = AtomicU64::new(0);

    /// The global allocator counts (call once, at start).
    pub fn enable() {
        COUNTING.store(true, Ordering::Relaxed);
    }

    /// Called by the global allocator on every allocation; allocates nothing itself.
    pub fn note_allocation() {
        if WATCHED.with(Cell::get) {
            COUNT.fetch_add(1, Ordering::Relaxed);
        }
    }

    pub(super) fn watch(on: bool) {
        WATCHED.with(|w| w.set(on));
    }

    /// Allocations counted so far, if the allocator counts.
    pub fn count() -> Option<u64> {
        COUNTING
            .load(Ordering::Relaxed)
            .then(|| COUNT.load(Ordering::Relaxed))
    }
}

/// Why a run ended. Every cause goes through the same safe stop.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum StopCause {
    /// The configured duration was reached: the normal end.
    Duration,
    /// Too many consecutive cycles without feedback.
    NoFeedback,
    /// The drive's heartbeat was lost.
    HeartbeatLost,
    /// The drive sent an EMCY.
    Emcy,
    /// The statusword reported a fault or the drive left operation enabled.
    DriveFault,
    /// |q_M| exceeded its limit.
    PositionLimit,
    /// |qdot_M| exceeded its limit.
    VelocityLimit,
    /// SIGINT.
    Sigint,
    /// SIGTERM.
    Sigterm,
    /// The bus failed (e.g. the interface went down).
    BusError,
    /// The drive rebooted mid-run (its boot-up message, or its heartbeat left
    /// operational): no setpoint goes into it again.
    DriveRebooted,
    /// An NMT command to the drive from someone else (stop, pre-operational, reset).
    ForeignNmt,
    /// SYNCs from a second producer while the daemon produces them.
    SecondSyncProducer,
    /// Another master's setpoint for the drive, which it takes beside the run's: a frame on
    /// the run's RPDO COB-ID, or an SDO write of [`SETPOINT_OBJECTS`].
    ForeignSetpoint,
    /// The SYNC a realtime follower follows stopped coming every `cycle.period_us`, the
    /// period its gains are for (the median of its last intervals off by more than 10 %):
    /// its producer changed its period, or a second producer joined it.
    SyncPeriod,
    /// The transmit queue stayed full (ENOBUFS) for `limits.max_tx_queue_full` cycles
    /// in a row.
    TxQueueFull,
    /// The CAN controller went bus-off (an error frame said so).
    BusOff,
    /// The controller went error-passive and `bus.stop_on_error_passive` is set.
    ErrorPassive,
    /// An MCAP log could not be written (a full disk, a removed device) and
    /// `logging.on_error` is `stop`.
    LogFailed,
}

impl StopCause {
    /// The name in the run report and the MCAP (`duration`, `position_limit`, ...).
    pub fn name(self) -> &'static str {
        match self {
            Self::Duration => "duration",
            Self::NoFeedback => "no_feedback",
            Self::HeartbeatLost => "heartbeat_lost",
            Self::Emcy => "emcy",
            Self::DriveFault => "drive_fault",
            Self::PositionLimit => "position_limit",
            Self::VelocityLimit => "velocity_limit",
            Self::Sigint => "sigint",
            Self::Sigterm => "sigterm",
            Self::BusError => "bus_error",
            Self::DriveRebooted => "drive_rebooted",
            Self::ForeignNmt => "foreign_nmt",
            Self::SecondSyncProducer => "second_sync_producer",
            Self::ForeignSetpoint => "foreign_setpoint",
            Self::SyncPeriod => "sync_period",
            Self::TxQueueFull => "tx_queue_full",
            Self::BusOff => "bus_off",
            Self::ErrorPassive => "error_passive",
            Self::LogFailed => "log_failed",
        }
    }

    /// The process exit code for this cause: 0 only for the normal end.
    pub fn exit_code(self) -> u8 {
        match self {
            Self::Duration => 0,
            Self::Sigint => 130,
            Self::Sigterm => 143,
            _ => 1,
        }
    }
}

#[cfg(test)]
#[test]
fn sdo_writes_are_told_from_reads_segments_and_garbage() {
    let f = |b: &[u8]| CanFrame::standard(0x601, b);
    let at = |b: &[u8]| sdo_write_target(&f(b), 0x601);
    // Expedited and segmented initiate downloads; an initiate block download.
    assert_eq!(at(&[0x2B, 0x40, 0x60, 0, 6, 0, 0, 0]), Some((0x6040, 0)));
    assert_eq!(at(&[0x21, 0x08, 0x10, 0, 9, 0, 0, 0]), Some((0x1008, 0)));
    assert_eq!(at(&[0xC6, 0x50, 0x1F, 1, 0, 1, 0, 0]), Some((0x1F50, 1)));
    // Reads, a download segment, a block's end (subcommand 1), an abort: no write begins.
    assert_eq!(at(&[0x40, 0x41, 0x60, 0, 0, 0, 0, 0]), None);
    assert_eq!(at(&[0x00, 1, 2, 3, 4, 5, 6, 7]), None);
    assert_eq!(at(&[0xC1, 0, 0, 0, 0, 0, 0, 0]), None);
    assert_eq!(at(&[0x80, 0x40, 0x60, 0, 0, 0, 0, 5]), None);
    // Short and empty frames: nothing, and no panic.
    assert_eq!(at(&[0x2B, 0x40]), None);
    assert_eq!(at(&[]), None);
}

#[cfg(test)]
#[test]
fn stop_cause_names_are_the_report_s() {
    for c in [
        StopCause::Duration,
        StopCause::NoFeedback,
        StopCause::HeartbeatLost,
        StopCause::Emcy,
        StopCause::DriveFault,
        StopCause::PositionLimit,
        StopCause::VelocityLimit,
        StopCause::Sigint,
        StopCause::Sigterm,
        StopCause::BusError,
        StopCause::DriveRebooted,
        StopCause::ForeignNmt,
        StopCause::SecondSyncProducer,
        StopCause::ForeignSetpoint,
        StopCause::SyncPeriod,
        StopCause::TxQueueFull,
        StopCause::BusOff,
        StopCause::ErrorPassive,
        StopCause::LogFailed,
    ] {
        assert_eq!(serde_json::to_value(c).unwrap(), c.name());
    }
}

/// The cycle's and the supervisor's hearings of one foreign NMT command give one record;
/// another command, or the same one later, another.
#[cfg(test)]
#[test]
fn a_foreign_nmt_command_is_logged_once_by_whoever_hears_it_first() {
    let shared = Shared::default();
    let t = Instant::now();
    let pre_op = NmtCommand::EnterPreOperational;
    assert!(shared.first_to_log_nmt(pre_op, t));
    // The other socket, the same kernel stamp, or a read a few milliseconds off.
    assert!(!shared.first_to_log_nmt(pre_op, t));
    assert!(!shared.first_to_log_nmt(pre_op, t + Duration::from_millis(4)));
    assert!(shared.first_to_log_nmt(NmtCommand::Stop, t + Duration::from_millis(5)));
    assert!(shared.first_to_log_nmt(pre_op, t + Duration::from_secs(1)));
}

/// Shared between the cycle thread and the tokio side: a stop request and a status snapshot.
#[derive(Debug, Default)]
pub struct Shared {
    stop: AtomicBool,
    cause: Mutex<Option<StopCause>>,
    /// Cycles done.
    pub cycles: AtomicU64,
    /// Bits of the last reference \[rad\].
    pub reference_bits: AtomicU64,
    /// Bits of the last position \[rad\].
    pub position_bits: AtomicU64,
    /// Bits of the last torque command \[Nm\].
    pub torque_bits: AtomicU64,
    /// Last statusword.
    pub statusword: AtomicU32,
    /// Missed-feedback cycles.
    pub missed: AtomicU64,
    /// Overrun periods.
    pub overruns: AtomicU64,
    /// The cycle thread has finished its safe stop.
    pub finished: AtomicBool,
    /// How far the bus's clock runs ahead of the wall clock: set by a lockstep run, for
    /// what others stamp by the wall clock.
    pub lead: hil_log::Lead,
    /// The last foreign NMT command logged, and when it was heard.
    nmt_logged: Mutex<Option<(NmtCommand, Instant)>>,
}

/// Two hearings of one NMT command (the cycle's socket and the supervisor's) at most this
/// far apart are the same frame: their kernel stamps are equal, and sockets stamped on
/// read differ by their reads.
const SAME_NMT_WITHIN: Duration = Duration::from_millis(10);

impl Shared {
    /// Nothing done yet; a lockstep run's lead goes to `lead`.
    pub fn with_lead(lead: hil_log::Lead) -> Self {
        Self {
            lead,
            ..Self::default()
        }
    }

    /// Asks the cycle to stop; the first cause wins.
    pub fn request_stop(&self, cause: StopCause) {
        let mut c = self.cause.lock().unwrap_or_else(|e| e.into_inner());
        c.get_or_insert(cause);
        self.stop.store(true, Ordering::Release);
    }

    /// A stop was requested.
    pub fn stopping(&self) -> bool {
        self.stop.load(Ordering::Acquire)
    }

    /// The stop asked for, and its cause.
    pub fn requested(&self) -> Option<StopCause> {
        if !self.stop.load(Ordering::Acquire) {
            return None;
        }
        *self.cause.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Whether the NMT command to the drive from another master heard at `at` is still to
    /// be logged, by whichever of the cycle and the supervisor hears it first: each has
    /// its own socket, and the supervisor's stop can end the cycle before the cycle reads
    /// the frame (the vcan0 suite saw the record lost so).
    pub fn first_to_log_nmt(&self, command: NmtCommand, at: Instant) -> bool {
        let mut last = self.nmt_logged.lock().unwrap_or_else(|e| e.into_inner());
        let same = last.is_some_and(|(c, t)| {
            c == command && t.max(at).duration_since(t.min(at)) <= SAME_NMT_WITHIN
        });
        if !same {
            *last = Some((command, at));
        }
        !same
    }

    /// A value stored as f64 bits.
    pub fn f64(a: &AtomicU64) -> f64 {
        f64::from_bits(a.load(Ordering::Relaxed))
    }
}

/// Unit conversions between the bus and SI.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Scaling {
    /// Position \[rad\] per count.
    pub rad_per_count: f64,
    /// 0x606C units per rad/s.
    pub velocity_units_per_rad_s: f64,
    /// The controller's velocity is the position difference over the period (for a drive
    /// whose velocity unit is coarse), not 0x606C.
    pub velocity_from_position: bool,
    /// 0x6076 \[Nm\].
    pub rated_torque_nm: f64,
    /// 0x6072 [per mille].
    pub max_torque_permille: u16,
}

/// Everything the cycle needs to know.
#[derive(Clone, Debug)]
pub struct CycleSetup {
    /// The drive.
    pub node: NodeId,
    /// Cycle period.
    pub period: Duration,
    /// Pacing.
    pub pace: Pace,
    /// Feedback deadline after SYNC.
    pub feedback_timeout: Duration,
    /// Send SYNC (or wait for another producer's).
    pub sync_producer: bool,
    /// Run length \[s\].
    pub duration_s: f64,
    /// Consecutive missed feedback that stops the run.
    pub max_missed: u32,
    /// Position limit \[rad\].
    pub max_position_rad: f64,
    /// Velocity limit \[rad/s\].
    pub max_velocity_rad_per_s: f64,
    /// Safe stop confirmation timeout.
    pub stop_timeout: Duration,
    /// Cycles in a row that lose a frame to a full transmit queue before the run stops.
    pub max_tx_queue_full: u32,
    /// Error-passive stops the run (else it is a warning, counted).
    pub stop_on_error_passive: bool,
    /// Scaling.
    pub scaling: Scaling,
    /// Reference.
    pub reference: ReferenceConfig,
    /// SCHED_FIFO priority.
    pub priority: Option<i32>,
    /// mlockall.
    pub lock_memory: bool,
    /// Pin the cycle thread to this CPU.
    pub cpu: Option<usize>,
}

/// Summary statistics of one timing quantity \[us\]. Without samples (`count` 0: the
/// wake-ups of a run that waits for no deadline) each figure is `None`, never a 0 that
/// was not measured.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Default, schemars::JsonSchema)]
pub struct Stats {
    /// Smallest.
    pub min: Option<f64>,
    /// Median.
    pub p50: Option<f64>,
    /// 99th percentile.
    pub p99: Option<f64>,
    /// Largest.
    pub max: Option<f64>,
    /// Samples.
    pub count: u64,
}

/// Timing statistics of a run.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Default, schemars::JsonSchema)]
pub struct TimingSummary {
    /// Wake-up latency against the deadline (realtime pace only: none in `asap` and
    /// `lockstep`, which wait for no deadline).
    pub wake_latency: Stats,
    /// SYNC to the last feedback frame.
    pub sync_to_feedback: Stats,
    /// Feedback to RPDO sent.
    pub compute: Stats,
}

/// What a run did.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct CycleSummary {
    /// Cycles executed.
    pub cycles: u64,
    /// Cycles without feedback.
    pub missed_feedback: u64,
    /// Periods skipped because a cycle ran late.
    pub overruns: u64,
    /// Lockstep: SYNCs that went out after their period began because the modeled bus was
    /// still carrying earlier frames (a cycle's frames, with whatever else was on the bus,
    /// longer than the period at `bus.bitrate`). Zero in the other paces, where the bus's
    /// time is the host's.
    pub late_syncs: u64,
    /// Frames on the feedback ids with the wrong length, rejected and not used.
    pub rejected_frames: u64,
    /// Stale feedback frames (from an earlier cycle) discarded.
    pub stale_frames: u64,
    /// Reference minus position at the end \[rad\].
    pub final_error_rad: f64,
    /// Why it ended.
    pub stop_cause: StopCause,
    /// The drive confirmed the stop (not producing torque, torque actual 0).
    pub stop_confirmed: bool,
    /// The drive's last reported state.
    pub final_state: Option<State>,
    /// Where `final_state` comes from: `tpdo` (its last TPDO1), `sdo` (read at the end,
    /// when the PDOs had stopped) or `none`.
    pub final_state_from: &'static str,
    /// Timing \[us\].
    pub timing_us: TimingSummary,
    /// Wall time of the cycle loop, from the first cycle to the stop cause \[s\].
    pub loop_wall_s: f64,
    /// When the first cycle began: the caller measures from it to the logs finished.
    #[serde(skip)]
    pub loop_started: Instant,
    /// CPU time of the cycle thread, bring-up excluded, safe stop included \[s\].
    pub cycle_cpu_s: f64,
    /// Frames the transmit queue refused (ENOBUFS): dropped, never sent late.
    pub tx_dropped_frames: u64,
    /// Cycles that lost a frame to a full transmit queue.
    pub tx_queue_full_cycles: u64,
    /// No TPDO1 came during the safe stop (or it was skipped): the final state is not
    /// the drive's word; the caller asks it by SDO.
    pub pdos_stopped: bool,
    /// CAN error frames of the cycle's socket, counted by class (`bus_off`,
    /// `error_passive`, `error_warning`, `no_ack`, ...).
    pub can_errors: std::collections::BTreeMap<&'static str, u64>,
    /// The highest transmit and receive error counters the controller reported.
    pub error_counters_max: (u8, u8),
}

/// Streaming statistics of one timing series \[us\]: exact min, max and count, p50 and p99
/// from an HDR histogram (3 significant digits, 1 ns to 100 s). Constant memory, however
/// long the run: no sample is stored.
struct Samples {
    hist: hdrhistogram::Histogram<u64>,
    min: f64,
    max: f64,
    count: u64,
}

impl Samples {
    fn new() -> Self {
        Self {
            hist: hdrhistogram::Histogram::new_with_bounds(1, 100_000_000_000, 3)
                .unwrap_or_else(|_| unreachable!("valid bounds")),
            min: f64::INFINITY,
            max: f64::NEG_INFINITY,
            count: 0,
        }
    }
    fn push(&mut self, us: f64) {
        if !us.is_finite() {
            return;
        }
        self.min = self.min.min(us);
        self.max = self.max.max(us);
        self.count += 1;
        // Saturating: a value beyond the range counts at its top.
        self.hist
            .saturating_record((us * 1e3).round().max(1.0) as u64);
    }
    fn stats(&mut self) -> Stats {
        if self.count == 0 {
            return Stats::default();
        }
        let q = |p: f64| {
            let v = self.hist.value_at_quantile(p) as f64 * 1e-3;
            Some(v.clamp(self.min, self.max))
        };
        Stats {
            min: Some(self.min),
            p50: q(0.5),
            p99: q(0.99),
            max: Some(self.max),
            count: self.count,
        }
    }
}

impl Stats {
    /// Min, median, 99th percentile and max, where there were samples.
    pub fn figures(&self) -> Option<(f64, f64, f64, f64)> {
        Some((self.min?, self.p50?, self.p99?, self.max?))
    }

    /// Min, median, 99th percentile (nearest rank) and max of the finite values.
    pub fn of(mut v: Vec<f64>) -> Self {
        v.retain(|x| x.is_finite());
        if v.is_empty() {
            return Self::default();
        }
        v.sort_by(f64::total_cmp);
        let q = |p: f64| Some(v[((v.len() - 1) as f64 * p).round() as usize]);
        Self {
            min: q(0.0),
            p50: q(0.5),
            p99: q(0.99),
            max: q(1.0),
            count: v.len() as u64,
        }
    }
}

/// Sleeps to an absolute instant on CLOCK_MONOTONIC (`clock_nanosleep`, TIMER_ABSTIME).
struct Sleeper {
    anchor: Instant,
    anchor_ts: libc::timespec,
}

impl Sleeper {
    fn new() -> Self {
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

    fn sleep_until(&self, t: Instant) {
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

fn realtime_setup(priority: Option<i32>, lock_memory: bool, cpu: Option<usize>) {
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

struct Loop<'a> {
    bus: &'a dyn Bus,
    setup: &'a CycleSetup,
    shared: &'a Shared,
    log: Option<&'a LogSender<DaemonRecord>>,
    clock: LogClock,
    sync: SyncProducer,
    tpdo1: u16,
    tpdo2: u16,
    rpdo1: u16,
    rejected: u64,
    stale: u64,
    last_state: Option<State>,
    last_statusword: u16,
    /// Failed bus operations (reads and writes).
    bus_errors: std::cell::Cell<u64>,
    /// Frames refused by a full transmit queue.
    tx_dropped: std::cell::Cell<u64>,
    /// Seen on the bus: the drive rebooted or left operational, or another master sent
    /// it an NMT command, SYNCs or setpoints.
    lost_control: Option<StopCause>,
    /// SYNCs received while producing them: another producer's (a socket does not get
    /// its own frames back).
    foreign_syncs: u32,
    /// Another master's SDO writes to the drive so far.
    foreign_sdo_writes: u32,
    /// Error frames by class, and the highest error counters.
    can_errors: std::collections::BTreeMap<&'static str, u64>,
    error_counters_max: (u8, u8),
    /// An error frame that ends the run (bus-off; error-passive if so configured).
    bus_stop: Option<StopCause>,
    /// A follower's SYNC met by [`Loop::drain`]: the next cycle's, with its feedback still
    /// queued behind it; taken by [`Loop::wait_sync`].
    pending_sync: Option<Instant>,
    /// A realtime follower's watch on the period of the SYNC it follows.
    followed: Option<FollowedSync>,
}

/// Intervals between a followed SYNC's arrivals whose median the cycle checks, at each
/// SYNC: a changed period stops the run at the 32nd interval at the new period; a second
/// producer at the period beside the followed one, within 64. What passes (31 intervals
/// among 64 at most) does not: skipped periods, stalls of either host, or the burst of a
/// producer that caught up after one (in a loaded test run, sixteen intervals were not
/// enough: such a burst stopped runs in their first cycles).
pub const FOLLOWED_INTERVALS: usize = 64;

/// A realtime follower's watch on the SYNC it follows, all through the run: the check the
/// bring-up made before the drive was enabled ([`crate::master::followed_period`]), on the
/// last [`FOLLOWED_INTERVALS`] intervals. A producer that changed its period, or a second
/// producer beside it, would run the gains at a period they were not designed for (at
/// 10 ms, experiment 2's gains are unstable in every partition).
#[derive(Debug)]
struct FollowedSync {
    period: Duration,
    last: Option<Instant>,
    intervals: [Duration; FOLLOWED_INTERVALS],
    /// Intervals seen so far.
    seen: usize,
}

impl FollowedSync {
    fn new(period: Duration) -> Self {
        Self {
            period,
            last: None,
            intervals: [Duration::ZERO; FOLLOWED_INTERVALS],
            seen: 0,
        }
    }

    /// A SYNC arrived at `at`: the median of the last intervals, if it is off the period.
    fn heard(&mut self, at: Instant) -> Option<Duration> {
        let last = self.last.replace(at)?;
        self.intervals[self.seen % FOLLOWED_INTERVALS] = at.saturating_duration_since(last);
        self.seen += 1;
        if self.seen < FOLLOWED_INTERVALS {
            return None;
        }
        let mut sorted = self.intervals;
        let (measured, off) = crate::master::followed_period(&mut sorted, self.period);
        off.then_some(measured)
    }
}

#[cfg(test)]
#[test]
fn a_followers_watch_stops_at_a_changed_period_or_a_second_producer_not_at_jitter() {
    let ms = |m: f64| Duration::from_secs_f64(m / 1e3);
    // The SYNCs after `gaps` [ms] (the first at 0): the one at which the watch stopped
    // the run, and the median it measured.
    let watch = |gaps: &[f64]| -> Option<(usize, Duration)> {
        let mut w = FollowedSync::new(ms(1.0));
        let mut t = Instant::now();
        for (i, g) in std::iter::once(&0.0).chain(gaps).enumerate() {
            t += ms(*g);
            if let Some(m) = w.heard(t) {
                return Some((i, m));
            }
        }
        None
    };
    // Jitter of 8 % both ways, a period skipped every eighth, a host stalled for 50 ms:
    // 1000 SYNCs, no stop.
    let steady: Vec<f64> = (0..1000)
        .map(|i| match i {
            500 => 50.0,
            i if i % 8 == 0 => 2.0,
            i => [0.92, 1.08][i % 2],
        })
        .collect();
    assert_eq!(watch(&steady), None);
    // 31 long intervals among 64 do not stop it, 32 do; nor 31 intervals of 1 us (a burst
    // of 32 SYNCs from a producer catching up after a stall).
    let with = |n: usize, gap: f64| {
        let mut v = vec![1.0; 100];
        v.extend(std::iter::repeat_n(gap, n));
        v.extend([1.0; 100]);
        v
    };
    assert_eq!(watch(&with(31, 2.0)), None);
    assert_eq!(watch(&with(32, 2.0)), Some((132, ms(1.5))));
    assert_eq!(watch(&with(31, 0.001)), None);
    // The producer at 2 ms, or 0.5 ms, from the 101st interval on: stopped at the 32nd
    // interval at it (SYNC 132), the median half-way.
    for (new, median) in [(2.0, 1.5), (0.5, 0.75)] {
        let mut changed = vec![1.0; 100];
        changed.extend([new; 100]);
        assert_eq!(watch(&changed), Some((132, ms(median))), "{new} ms");
    }
    // A second producer at the period joins, 0.05 ms after the followed one: stopped
    // within 64 intervals, at half the period.
    let mut joined = vec![1.0; 100];
    joined.extend((0..100).map(|i| [0.05, 0.95][i % 2]));
    let (at, median) = watch(&joined).unwrap_or_else(|| panic!("not stopped"));
    assert!((101..=164).contains(&at), "{at}");
    assert_eq!(median, ms(0.5));
    // Nothing is checked before 64 intervals.
    assert_eq!(watch(&[5.0; 63]), None);
    assert!(watch(&[5.0; 64]).is_some());
}

/// An NMT command's name in the log (`Stop`, `EnterPreOperational`, ...).
pub fn nmt_name(c: NmtCommand) -> &'static str {
    match c {
        NmtCommand::Start => "Start",
        NmtCommand::Stop => "Stop",
        NmtCommand::EnterPreOperational => "EnterPreOperational",
        NmtCommand::ResetNode => "ResetNode",
        NmtCommand::ResetCommunication => "ResetCommunication",
    }
}

/// SYNCs from another producer before the run stops with `second_sync_producer`.
const FOREIGN_SYNCS: u32 = 3;

/// The objects another master's SDO write of which stops the run (`foreign_setpoint`):
/// the controlword, the mode of operation and the target torque, which the run sets.
/// Other writes are logged and warned of, and the run goes on.
pub const SETPOINT_OBJECTS: [u16; 3] = [0x6040, 0x6060, 0x6071];

/// Another master's SDO writes warned of on stderr; the rest are logged only.
const FOREIGN_SDO_WARNINGS: u32 = 10;

/// The object an SDO request starts writing (`index`, `sub`): an initiate download, or
/// an initiate block download; `None` for reads, segments and anything malformed.
fn sdo_write_target(f: &CanFrame, cob_id: u16) -> Option<(u16, u8)> {
    if let Ok(SdoRequest::InitiateDownload { index, sub, .. }) = SdoRequest::decode(f, cob_id) {
        return Some((index, sub));
    }
    // Block download (ccs 6, subcommand 0: initiate), which the codec does not decode.
    match f.data() {
        [b0, i0, i1, sub, ..] if b0 >> 5 == 6 && b0 & 1 == 0 => {
            Some((u16::from_le_bytes([*i0, *i1]), *sub))
        }
        _ => None,
    }
}

/// The reports' line for `late` late SYNCs ([`CycleSummary::late_syncs`]); none for none.
pub fn late_syncs_line(late: u64) -> Option<String> {
    (late > 0).then(|| {
        format!(
            "late SYNCs {late}: the modeled bus was still carrying earlier frames when their period began (the period is too short for a cycle's frames on that bus)\n"
        )
    })
}

/// Cycles between two updates of a lockstep run's [`Shared::lead`]: a wall-clock read
/// each (a lockstep cycle makes none otherwise); what others stamp by the wall clock
/// lands within as many periods of its place on the run's timeline.
const LEAD_EVERY: u64 = 10;

/// Cycles that lost a frame to a full transmit queue: in all, and in a row.
struct QueueFullCount {
    cycles: u64,
    in_a_row: u32,
    limit: u32,
}

impl QueueFullCount {
    /// One more such cycle; true when that makes `limit` in a row.
    fn hit(&mut self) -> bool {
        self.cycles += 1;
        self.in_a_row += 1;
        self.in_a_row >= self.limit
    }
}

/// Why a frame did not go out.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum SendFail {
    /// The transmit queue was full: this frame is lost, the bus works.
    QueueFull,
    /// The bus failed.
    Bus,
}

impl Loop<'_> {
    /// Logs a failed bus operation: the first in full, later ones only counted.
    fn bus_failed(&self, e: &can_protocol::bus::BusError) {
        let n = self.bus_errors.get();
        if n == 0 {
            tracing::error!("{e}");
        }
        self.bus_errors.set(n + 1);
    }

    fn send(&self, f: &CanFrame) -> Result<(), SendFail> {
        let sent = match self.bus.send_frame(f) {
            Ok(at) => at,
            Err(e) if e.is_queue_full() => {
                let n = self.tx_dropped.get();
                if n == 0 {
                    tracing::warn!("{e} (counted from here on)");
                }
                self.tx_dropped.set(n + 1);
                return Err(SendFail::QueueFull);
            }
            Err(e) => {
                self.bus_failed(&e);
                return Err(SendFail::Bus);
            }
        };
        if let Some(l) = self.log {
            l.log(DaemonRecord::Frame {
                dir: Direction::Tx,
                frame: *f,
                at_ns: self.clock.ns(sent),
            });
        }
        Ok(())
    }

    fn rpdo(&self, controlword: u16, torque_permille: i16) -> Result<(), SendFail> {
        let [c0, c1] = controlword.to_le_bytes();
        let [t0, t1] = torque_permille.to_le_bytes();
        self.send(&CanFrame::standard(self.rpdo1, &[c0, c1, t0, t1]))
    }

    /// Discards feedback frames left over from an earlier cycle. A follower stops at a
    /// SYNC, kept for [`Loop::wait_sync`]: it began the next cycle, and what came after it
    /// is that cycle's feedback.
    fn drain(&mut self) -> Result<(), ()> {
        let past = self.bus.now();
        while let Some(r) = self
            .bus
            .read_frame_deadline(past)
            .map_err(|e| self.bus_failed(&e))?
        {
            self.note_rx(&r.frame, r.timestamp);
            self.watch_control(&r.frame, r.timestamp);
            if !self.setup.sync_producer && r.frame.standard_id() == Some(SYNC) {
                self.pending_sync = Some(r.timestamp);
                return Ok(());
            }
            let expected = match r.frame.standard_id() {
                Some(id) if id == self.tpdo1 => Some(8),
                Some(id) if id == self.tpdo2 => Some(4),
                _ => None,
            };
            if expected.is_some_and(|n| r.frame.is_remote() || r.frame.dlc() != n) {
                self.rejected += 1;
                tracing::warn!("rejected feedback frame {}: wrong length", r.frame);
            } else {
                self.stale += 1;
            }
        }
        Ok(())
    }

    /// The controller's error frames since the last look: counted, logged, and bus-off
    /// (or error-passive, if configured) ends the run.
    fn poll_errors(&mut self) {
        while let Some(e) = self.bus.take_error() {
            let classes = ErrorClass::of(&e);
            for c in &classes {
                let n = self.can_errors.entry(c.name()).or_insert(0);
                *n += 1;
                if *n == 1 || matches!(c, ErrorClass::BusOff | ErrorClass::ErrorPassive) {
                    tracing::warn!("CAN error frame: {e} ({})", c.name());
                }
                self.log_drive(DriveStateRecord::CanError { class: c.name() });
                match c {
                    ErrorClass::BusOff => {
                        self.bus_stop.get_or_insert(StopCause::BusOff);
                    }
                    ErrorClass::ErrorPassive if self.setup.stop_on_error_passive => {
                        self.bus_stop.get_or_insert(StopCause::ErrorPassive);
                    }
                    _ => {}
                }
            }
            if let Some((tx, rx)) = e.counters() {
                let (t, r) = self.error_counters_max;
                self.error_counters_max = (t.max(tx), r.max(rx));
            }
        }
    }

    /// The drive's heartbeat or an NMT command to it: does the run still control it?
    fn watch_control(&mut self, f: &CanFrame, at: Instant) {
        if self.lost_control.is_some() {
            return;
        }
        let node = self.setup.node;
        if f.standard_id() == Some(SYNC) {
            if self.setup.sync_producer {
                self.foreign_syncs += 1;
                if self.foreign_syncs == FOREIGN_SYNCS {
                    tracing::error!(
                        "{FOREIGN_SYNCS} SYNCs from another producer while this run produces them"
                    );
                    self.lost_control = Some(StopCause::SecondSyncProducer);
                }
            } else if let Some(measured) = self.followed.as_mut().and_then(|w| w.heard(at)) {
                tracing::error!(
                    "the SYNC followed now comes every {:.3} ms (the median of its last {FOLLOWED_INTERVALS} intervals), not every cycle.period_us = {} us, the period the gains are for: its producer changed its period, or a second SYNC producer joined it",
                    measured.as_secs_f64() * 1e3,
                    self.setup.period.as_micros()
                );
                self.lost_control = Some(StopCause::SyncPeriod);
            }
            return;
        }
        if f.standard_id() == Some(self.rpdo1) {
            // A socket never receives its own frames: another master's setpoint, which the
            // drive takes beside (or instead of) this run's.
            tracing::error!(
                "a frame on COB-ID 0x{:03X}, this run's RPDO to node {node}, from another master mid-run ({f}): the drive takes its setpoints from two masters",
                self.rpdo1
            );
            self.log_drive(DriveStateRecord::ForeignRpdo { cob_id: self.rpdo1 });
            self.lost_control = Some(StopCause::ForeignSetpoint);
            return;
        }
        if f.standard_id() == Some(cob::sdo_rx(node)) {
            // This run sends no SDO while the cycle runs: another client's request.
            if let Some((index, sub)) = sdo_write_target(f, cob::sdo_rx(node)) {
                self.foreign_sdo_write(index, sub);
            }
            return;
        }
        if let Ok(hb) = Heartbeat::decode(f)
            && hb.node == node
            && (hb.is_boot_up() || hb.state != NmtState::Operational)
        {
            tracing::error!(
                "node {node} {} mid-run: the drive rebooted or left operational",
                if hb.is_boot_up() {
                    "sent its boot-up message".to_owned()
                } else {
                    format!("reports {:?} in its heartbeat", hb.state)
                }
            );
            self.lost_control = Some(StopCause::DriveRebooted);
        } else if let Ok(m) = NmtMessage::decode(f)
            && m.addresses(node)
            && m.command != NmtCommand::Start
        {
            tracing::error!(
                "NMT {:?} to node {node} from another master mid-run",
                m.command
            );
            if self.log.is_some() && self.shared.first_to_log_nmt(m.command, at) {
                self.log_drive(DriveStateRecord::ForeignNmt {
                    command: nmt_name(m.command),
                });
            }
            self.lost_control = Some(StopCause::ForeignNmt);
        }
    }

    /// Another master writes object `index:sub` of the drive: logged, warned of, and for
    /// [`SETPOINT_OBJECTS`] the end of the run.
    fn foreign_sdo_write(&mut self, index: u16, sub: u8) {
        let node = self.setup.node;
        let setpoint = SETPOINT_OBJECTS.contains(&index);
        self.foreign_sdo_writes += 1;
        if setpoint {
            tracing::error!(
                "another master writes 0x{index:04X}:{sub:02X} of node {node} by SDO mid-run, an object this run sets: the drive takes its setpoints from two masters"
            );
            self.lost_control = Some(StopCause::ForeignSetpoint);
        } else if self.foreign_sdo_writes <= FOREIGN_SDO_WARNINGS {
            tracing::warn!(
                "another master writes 0x{index:04X}:{sub:02X} of node {node} by SDO mid-run (logged on /drive/state{})",
                if self.foreign_sdo_writes == FOREIGN_SDO_WARNINGS {
                    "; further ones there only"
                } else {
                    ""
                }
            );
        }
        self.log_drive(DriveStateRecord::ForeignSdoWrite { index, sub });
    }

    /// A `/drive/state` record, stamped now on the cycle's clock.
    fn log_drive(&self, record: DriveStateRecord) {
        if let Some(l) = self.log {
            l.log(DaemonRecord::Drive(record, self.clock.ns(self.bus.now())));
        }
    }

    fn note_rx(&self, f: &CanFrame, at: Instant) {
        if let Some(l) = self.log {
            l.log(DaemonRecord::Frame {
                dir: Direction::Rx,
                frame: *f,
                at_ns: self.clock.ns(at),
            });
        }
    }

    /// Waits for SYNC from another producer, until `deadline`.
    fn wait_sync(&mut self, deadline: Instant) -> Result<Option<Instant>, ()> {
        if let Some(t) = self.pending_sync.take() {
            return Ok(Some(t));
        }
        while let Some(r) = self
            .bus
            .read_frame_deadline(deadline)
            .map_err(|e| self.bus_failed(&e))?
        {
            self.note_rx(&r.frame, r.timestamp);
            self.watch_control(&r.frame, r.timestamp);
            if r.frame.standard_id() == Some(SYNC) {
                return Ok(Some(r.timestamp));
            }
        }
        Ok(None)
    }

    /// Receives TPDO1 and TPDO2 until both are in or the deadline passes.
    fn feedback(&mut self, deadline: Instant) -> Result<Feedback, ()> {
        let mut fb = Feedback::default();
        while !fb.complete() {
            let Some(r) = self
                .bus
                .read_frame_deadline(deadline)
                .map_err(|e| self.bus_failed(&e))?
            else {
                break;
            };
            self.note_rx(&r.frame, r.timestamp);
            self.watch_control(&r.frame, r.timestamp);
            if matches!(
                self.lost_control,
                Some(StopCause::DriveRebooted | StopCause::ForeignNmt)
            ) {
                // No feedback is coming from a drive the run lost: stop waiting for it.
                break;
            }
            if fb.absorb(&r.frame, r.timestamp, self.tpdo1, self.tpdo2) == Absorbed::Rejected {
                // Looks like the drive's feedback but has the wrong length: not used.
                self.rejected += 1;
                tracing::warn!("rejected feedback frame {}: wrong length", r.frame);
            }
        }
        if fb.got_tpdo1 {
            let state = State::from_statusword(fb.statusword);
            if state != self.last_state || self.last_statusword != fb.statusword {
                if state != self.last_state {
                    self.log_drive(DriveStateRecord::State {
                        state,
                        state_code: state.map_or(-1, |s| s.code() as i8),
                        statusword: fb.statusword,
                    });
                }
                self.last_state = state;
                self.last_statusword = fb.statusword;
            }
        }
        Ok(fb)
    }

    /// Waits for `deadline`: realtime sleeps to it; in virtual time a simulated bus's
    /// clock moves on to it (lockstep), another's time is the host's (asap). Returns how
    /// far a simulated bus was past it already, still busy with earlier frames.
    fn pace(&self, sleeper: &Sleeper, deadline: Instant) -> Duration {
        if self.setup.pace == Pace::Realtime {
            sleeper.sleep_until(deadline);
            Duration::ZERO
        } else {
            self.bus.idle_until(deadline)
        }
    }

    /// A lockstep run's bus clock against the wall clock, for what others stamp by it.
    fn publish_lead(&self, shared: &Shared) {
        if self.setup.pace == Pace::Lockstep {
            shared
                .lead
                .set(self.bus.now().saturating_duration_since(Instant::now()));
        }
    }

    /// The safe stop: zero torque, quick stop, disable voltage, each confirmed through the
    /// TPDOs, until the drive confirms or the stop timeout. Returns (confirmed, last torque
    /// actual, a TPDO1 came at all).
    ///
    /// Zero torque is held enabled (controlword 0x000F) only for a drive last seen in
    /// operation enabled and under this run's sole command. One that left it, or that
    /// another master commands too (`foreign_setpoint`, whose effect the TPDOs may not show
    /// yet), goes straight to quick stop: a safe stop never enables a drive again.
    ///
    /// A bus that fails (interface down) is retried every period until the timeout: if it
    /// comes back in time the stop is still confirmed; otherwise the drive's own watchdogs
    /// act. On the bus's clock, as the cycle is: in lockstep its timeout is virtual time, so
    /// the stop is the same however fast the host runs it.
    fn safe_stop(&mut self, sleeper: &Sleeper, cause: StopCause) -> (bool, i16, bool) {
        let s = self.setup;
        let start = self.bus.now();
        let end = start + s.stop_timeout;
        let quick_stop_until = start + s.stop_timeout / 2;
        let mut deadline = start;
        let mut torque = i16::MAX;
        let left_operation = matches!(self.last_state, Some(st) if st != State::OperationEnabled);
        let mut phase = u8::from(left_operation || cause == StopCause::ForeignSetpoint);
        let mut heard = false;
        while self.bus.now() < end {
            deadline += s.period;
            self.pace(sleeper, deadline);
            // Counted during the stop too (a bus-off controller restarting, say).
            self.poll_errors();
            let cw = match phase {
                0 => 0x000F,
                1 => 0x0002,
                _ => 0x0000,
            };
            let sent = self.rpdo(cw, 0).and_then(|()| {
                if s.sync_producer {
                    let sync = self.sync.next_frame();
                    self.send(&sync)
                } else {
                    Ok(())
                }
            });
            let fb = sent
                .ok()
                .and_then(|()| self.feedback(self.bus.now() + s.feedback_timeout).ok());
            let Some(fb) = fb else {
                // The next period's wait: the wall's, or lockstep's (its clock moves on to
                // the deadline at the next `pace`).
                if s.pace != Pace::Lockstep {
                    sleeper.sleep_until(deadline);
                }
                continue;
            };
            if fb.got_tpdo1 {
                torque = fb.torque_permille;
                heard = true;
            }
            let state = self.last_state;
            phase = match phase {
                0 if fb.got_tpdo1 && fb.torque_permille == 0 => 1,
                1 if !matches!(
                    state,
                    Some(State::OperationEnabled | State::QuickStopActive)
                ) || self.bus.now() > quick_stop_until =>
                {
                    2
                }
                p => p,
            };
            let disabled = matches!(
                state,
                Some(
                    State::SwitchOnDisabled
                        | State::ReadyToSwitchOn
                        | State::Fault
                        | State::NotReadyToSwitchOn
                )
            );
            if phase == 2 && fb.got_tpdo1 && disabled && torque == 0 {
                return (true, torque, true);
            }
        }
        (false, torque, heard)
    }
}

/// The most frames of the bring-up logged from what the cycle's endpoint heard (a busy
/// bus's, beside it, are not the bring-up's).
pub const HEARD_AT_MOST: usize = 10_000;

/// Runs the cycle on `bus` until a stop cause, then the safe stop. Blocks; run it on its
/// own thread.
pub fn run(
    bus: &dyn Bus,
    setup: &CycleSetup,
    controller: Controller,
    shared: &Arc<Shared>,
    log: Option<&LogSender<DaemonRecord>>,
    clock: LogClock,
) -> CycleSummary {
    realtime_setup(setup.priority, setup.lock_memory, setup.cpu);
    let node = setup.node;
    let mut lp = Loop {
        bus,
        setup,
        shared,
        log,
        clock,
        sync: SyncProducer::new(SYNC, 0),
        tpdo1: cob::tpdo(1, node),
        tpdo2: cob::tpdo(2, node),
        rpdo1: cob::rpdo(1, node),
        rejected: 0,
        stale: 0,
        bus_errors: std::cell::Cell::new(0),
        tx_dropped: std::cell::Cell::new(0),
        lost_control: None,
        foreign_syncs: 0,
        foreign_sdo_writes: 0,
        can_errors: std::collections::BTreeMap::new(),
        error_counters_max: (0, 0),
        bus_stop: None,
        last_state: None,
        last_statusword: 0,
        pending_sync: None,
        followed: (!setup.sync_producer && setup.pace == Pace::Realtime)
            .then(|| FollowedSync::new(setup.period)),
    };
    // Feedback, and what ends control at once: the drive's boot-up message or heartbeat,
    // and NMT commands or setpoints to it from another master (seen here, before the next
    // setpoint goes out, not only by the supervisor a few cycles later; only here for
    // setpoints: the supervisor's socket hears this run's own); and another master's SDO
    // writes to the drive.
    let mut filters = vec![
        CanFilter::standard(lp.tpdo1),
        CanFilter::standard(lp.tpdo2),
        CanFilter::standard(cob::heartbeat(node)),
        CanFilter::standard(cob::NMT),
        CanFilter::standard(lp.rpdo1),
        CanFilter::standard(cob::sdo_rx(node)),
    ];
    // A follower waits for SYNC; a producer hears only others' (a second producer).
    filters.push(CanFilter::standard(SYNC));
    let _ = bus.set_filters(&filters);
    // What queued up during the bring-up (the boot-up message, pre-operational heartbeats,
    // the SDO exchange the tokio side's socket had) is history, not news of a reboot: it
    // is logged with the time each frame arrived, not acted on.
    for r in can_protocol::bus::queued(bus).take(HEARD_AT_MOST) {
        lp.note_rx(&r.frame, r.timestamp);
    }
    let period_s = setup.period.as_secs_f64();
    let (mut wake, mut s2f, mut compute) = (Samples::new(), Samples::new(), Samples::new());
    let sleeper = Sleeper::new();
    let mut state = CycleState::new(
        controller,
        setup.scaling,
        setup.reference.clone(),
        Supervision {
            max_missed: setup.max_missed,
            max_position_rad: setup.max_position_rad,
            max_velocity_rad_per_s: setup.max_velocity_rad_per_s,
        },
        period_s,
    );
    let mut slot: u64 = 0;
    let mut cycles: u64 = 0;
    let mut under_control = false;
    let mut overruns = 0u64;
    let mut late_syncs = 0u64;
    let mut queue_full = QueueFullCount {
        cycles: 0,
        in_a_row: 0,
        limit: setup.max_tx_queue_full,
    };
    let start = Instant::now();
    let cpu_start = hil_log::process::thread_cpu_s();
    // On the bus's clock: the wall clock, or a lockstep run's virtual time.
    let mut deadline = bus.now();
    // A follower paced by the wall clock has no deadlines of its own: each SYNC that comes
    // is its period's start (its own timer would drift against the producer's, and take
    // each SYNC up to a period late).
    let follows_sync = !setup.sync_producer && setup.pace == Pace::Realtime;
    let cause = loop {
        if let Some(c) = shared.requested() {
            break c;
        }
        if slot as f64 * period_s >= setup.duration_s {
            break StopCause::Duration;
        }
        // I/O: wait for the deadline, SYNC out (or in), feedback in.
        let late = if follows_sync {
            Duration::ZERO
        } else {
            lp.pace(&sleeper, deadline)
        };
        if !late.is_zero() {
            late_syncs += 1;
            if late_syncs == 1 {
                tracing::warn!(
                    "cycle {slot}: its SYNC goes out {} us after its period began: the modeled bus is still carrying earlier frames, so this period cannot carry a cycle's frames at bus.bitrate (counted as late_syncs)",
                    late.as_micros()
                );
            }
        }
        let woke = bus.now();
        if lp.drain().is_err() {
            break StopCause::BusError;
        }
        let t_sync = if setup.sync_producer {
            let f = lp.sync.next_frame();
            let t = bus.now();
            match lp.send(&f) {
                Ok(()) => t,
                Err(SendFail::Bus) => break StopCause::BusError,
                Err(SendFail::QueueFull) => {
                    // No SYNC, no cycle: the next period tries again, nothing is queued.
                    if queue_full.hit() {
                        break StopCause::TxQueueFull;
                    }
                    slot += 1;
                    deadline += setup.period;
                    continue;
                }
            }
        } else {
            match lp.wait_sync(woke + setup.period * 10) {
                // Taken past its feedback deadline (the host held the cycle up): a period
                // skipped, as a late producer skips one; the next SYNC is the next cycle.
                Ok(Some(t))
                    if follows_sync
                        && bus.now().saturating_duration_since(t) > setup.feedback_timeout =>
                {
                    overruns += 1;
                    slot += 1;
                    continue;
                }
                Ok(Some(t)) => t,
                Ok(None) => match state.no_sync() {
                    Some(c) => break c,
                    None => continue,
                },
                Err(()) => break StopCause::BusError,
            }
        };
        // When a follower had its SYNC (from the queue, or woken by it).
        let had_sync = follows_sync.then(|| bus.now());
        let Ok(fb) = lp.feedback(t_sync + setup.feedback_timeout) else {
            break StopCause::BusError;
        };
        lp.poll_errors();
        if let Some(c) = lp.bus_stop {
            break c;
        }
        if let Some(c) = lp.lost_control {
            // Before this cycle's setpoint: none goes into a drive the run lost.
            break c;
        }
        // The cycle itself: a plain step.
        let step = state.step(slot, &fb);
        // I/O: the command out, then the records.
        match lp.rpdo(0x000F, step.torque_permille) {
            Ok(()) => queue_full.in_a_row = 0,
            Err(SendFail::Bus) => break StopCause::BusError,
            // This cycle's command is lost; the next cycle sends the current one.
            Err(SendFail::QueueFull) if queue_full.hit() => break StopCause::TxQueueFull,
            Err(SendFail::QueueFull) => {}
        }
        let sent = bus.now();
        cycles += 1;
        if cycles.is_multiple_of(LEAD_EVERY) {
            lp.publish_lead(shared);
        }
        let ok = step.record.feedback_ok;
        if ok && !under_control {
            // Said once, for an operator (and the tests) to know control has begun: the
            // first cycle that closed the loop on the drive's feedback.
            under_control = true;
            tracing::info!(
                "first cycle done with the drive's feedback: the drive is under control"
            );
            // Steady state from here: every allocation of this thread is counted.
            alloc_watch::watch(true);
        }
        // Only a realtime cycle waits for a deadline; only a cycle with a feedback frame
        // has a time from SYNC to feedback and from feedback to command.
        let us = |later: Instant, earlier: Instant| {
            later.saturating_duration_since(earlier).as_secs_f64() * 1e6
        };
        // A follower's wake-up is from its SYNC's arrival.
        let wake_us = (setup.pace == Pace::Realtime).then(|| match had_sync {
            Some(had) => us(had, t_sync),
            None => us(woke, deadline),
        });
        let s2f_us = fb.last_at.map(|t| us(t, t_sync));
        let comp_us = fb.last_at.map(|t| us(sent, t));
        if let Some(w) = wake_us {
            wake.push(w);
        }
        if ok && let (Some(s), Some(c)) = (s2f_us, comp_us) {
            s2f.push(s);
            compute.push(c);
        }
        if let Some(l) = log {
            let at = lp.clock.ns(sent);
            l.log(DaemonRecord::Cycle(step.record, at));
            l.log(DaemonRecord::Timing(
                TimingRecord {
                    cycle: slot,
                    wake_latency_us: wake_us,
                    sync_to_feedback_us: s2f_us,
                    compute_us: comp_us,
                    missed_feedback: state.missed,
                    overruns,
                    late_syncs,
                },
                at,
            ));
        }
        let r = &step.record;
        shared.cycles.store(cycles, Ordering::Relaxed);
        shared
            .reference_bits
            .store(r.control.reference_rad.to_bits(), Ordering::Relaxed);
        shared
            .position_bits
            .store(r.q_m.to_bits(), Ordering::Relaxed);
        shared
            .torque_bits
            .store(r.control.command_nm.to_bits(), Ordering::Relaxed);
        shared
            .statusword
            .store(u32::from(fb.statusword), Ordering::Relaxed);
        shared.missed.store(state.missed, Ordering::Relaxed);
        shared.overruns.store(overruns, Ordering::Relaxed);
        // Supervision, after the command for this cycle went out.
        if let Some(c) = step.stop {
            break c;
        }
        // Next deadline; a late cycle skips the missed periods (counted), never bursts.
        slot += 1;
        deadline += setup.period;
        if setup.pace == Pace::Realtime && !follows_sync {
            let now = Instant::now();
            if now > deadline {
                let behind = (now - deadline).as_nanos() / setup.period.as_nanos().max(1);
                let skip = behind as u64 + 1;
                overruns += skip;
                slot += skip;
                deadline += setup.period * skip as u32;
            }
        }
    };
    alloc_watch::watch(false);
    let loop_wall_s = start.elapsed().as_secs_f64();
    lp.publish_lead(shared);
    tracing::info!("stopping: {cause:?}");
    let stopped_itself = matches!(cause, StopCause::DriveRebooted | StopCause::ForeignNmt);
    let (confirmed, heard) = if stopped_itself {
        // The drive is not in the state the run put it in: no setpoint goes into it, not
        // even the safe stop's; the caller asks its state by SDO.
        (false, false)
    } else {
        let (confirmed, _, heard) = lp.safe_stop(&sleeper, cause);
        (confirmed, heard)
    };
    if lp.bus_errors.get() > 1 {
        tracing::error!("{} bus operations failed in all", lp.bus_errors.get());
    }
    if stopped_itself {
        tracing::warn!("no safe stop sent: the drive left the state the run put it in ({cause:?})");
    } else if !confirmed {
        tracing::error!(
            "the drive did not confirm the safe stop within {:?}",
            setup.stop_timeout
        );
    }
    // What comes after the safe stop, after it on the run's timeline.
    lp.publish_lead(shared);
    shared.finished.store(true, Ordering::Release);
    let final_error_rad = state.final_error_rad();
    CycleSummary {
        cycles,
        missed_feedback: state.missed,
        overruns,
        late_syncs,
        rejected_frames: lp.rejected,
        stale_frames: lp.stale,
        final_error_rad,
        stop_cause: cause,
        stop_confirmed: confirmed,
        final_state: lp.last_state,
        final_state_from: if lp.last_state.is_some() {
            "tpdo"
        } else {
            "none"
        },
        timing_us: TimingSummary {
            wake_latency: wake.stats(),
            sync_to_feedback: s2f.stats(),
            compute: compute.stats(),
        },
        loop_wall_s,
        loop_started: start,
        cycle_cpu_s: hil_log::process::thread_cpu_s() - cpu_start,
        can_errors: std::mem::take(&mut lp.can_errors),
        error_counters_max: lp.error_counters_max,
        tx_dropped_frames: lp.tx_dropped.get(),
        tx_queue_full_cycles: queue_full.cycles,
        pdos_stopped: !heard,
    }
}
