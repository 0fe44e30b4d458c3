//! The cycle thread (ARCHITECTURE.md, "The cycle thread"): absolute deadlines, SYNC,
//! feedback up to a deadline inside the period, the command, RPDO1; then the safe stop. It
//! allocates nothing in steady state (timing samples are preallocated), never blocks on
//! logging, and never waits past its feedback deadline.
//!
//! [`run_source`] is set-up, `loop { tick }` and the summary. One period is
//! `tick::Cycle::tick`; its parts each have a file: the bus side (`io.rs`), the watches on
//! every frame read (`watch.rs`, `follow.rs`), one cycle's arithmetic as a plain step
//! (`step.rs`, which asks its [`CommandSource`] for the torque), the safe stop
//! (`safe_stop.rs`); and around them the stop causes, the shared snapshot, the statistics
//! and the thread's place on the host.

use std::sync::Arc;
use std::time::{Duration, Instant};

use can_protocol::bus::Bus;
use can_protocol::cob::NodeId;
use hil_log::{LogClock, LogSender};

use crate::config::{Pace, ReferenceConfig};
use crate::controller::Controller;
use crate::log::DaemonRecord;

pub mod alloc_watch;
mod follow;
mod io;
mod safe_stop;
mod shared;
mod stats;
mod step;
mod stop;
mod thread;
mod tick;
mod watch;

pub use follow::{FOLLOWED_INTERVALS, SYNC_PERIOD_TOLERANCE, followed_period};
pub use shared::Shared;
pub use stats::{CycleSummary, Stats, TimingSummary, late_syncs_line};
pub use step::{Absorbed, CommandSource, CycleState, Feedback, Step, Supervision, Tracking};
pub use stop::StopCause;
pub use thread::{CpuLatency, hold_cpu_latency, keep_off_cpu, thread_plan};
pub use watch::{SETPOINT_OBJECTS, nmt_name};

use tick::Cycle;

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

/// The most frames of the bring-up logged from what the cycle's endpoint heard (a busy
/// bus's, beside it, are not the bring-up's).
pub const HEARD_AT_MOST: usize = 10_000;

/// Runs the cycle on `bus`, commanding the LQ controller's torque, until a stop cause,
/// then the safe stop. Blocks; run it on its own thread.
pub fn run(
    bus: &dyn Bus,
    setup: &CycleSetup,
    controller: Controller,
    shared: &Arc<Shared>,
    log: Option<&LogSender<DaemonRecord>>,
    clock: LogClock,
) -> CycleSummary {
    let source = Tracking::new(controller, setup.reference.clone());
    run_source(bus, setup, source, shared, log, clock)
}

/// Runs the cycle on `bus`, commanding what `source` gives, until a stop cause, then the
/// safe stop: the bring-up before it, the watches, the records and the stop are the same
/// whatever the source. Blocks; run it on its own thread.
pub fn run_source<C: CommandSource>(
    bus: &dyn Bus,
    setup: &CycleSetup,
    source: C,
    shared: &Arc<Shared>,
    log: Option<&LogSender<DaemonRecord>>,
    clock: LogClock,
) -> CycleSummary {
    thread::realtime_setup(setup.priority, setup.lock_memory, setup.cpu);
    let mut cycle = Cycle::new(bus, setup, source, shared, log, clock);
    let start = Instant::now();
    let cpu_start = hil_log::process::thread_cpu_s();
    let cause = loop {
        if let Some(stop) = cycle.tick() {
            break stop;
        }
    };
    cycle.finish(cause, start, cpu_start)
}
