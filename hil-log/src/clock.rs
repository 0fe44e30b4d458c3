//! The logs' clocks: the monotonic clock mapped onto the Unix epoch, and a lockstep run's
//! lead of its bus clock over the wall clock.

use super::*;

/// Monotonic instants as Unix-epoch nanoseconds, anchored once at start.
#[derive(Clone, Copy, Debug)]
pub struct LogClock {
    start: Instant,
    unix_ns_at_start: u64,
}

impl LogClock {
    /// Anchored now.
    pub fn new() -> Self {
        let unix = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .unwrap_or_default();
        Self {
            start: Instant::now(),
            unix_ns_at_start: unix.as_nanos() as u64,
        }
    }

    /// `t` as Unix-epoch nanoseconds (earlier than the anchor counts as the anchor).
    pub fn ns(&self, t: Instant) -> u64 {
        self.unix_ns_at_start + t.saturating_duration_since(self.start).as_nanos() as u64
    }
}

impl Default for LogClock {
    fn default() -> Self {
        Self::new()
    }
}

/// How far a simulation's clock runs ahead of the wall clock. A lockstep run stamps its
/// cycle's and its drive's records in virtual time, which runs far ahead of the wall
/// clock; what others stamp by the wall clock meanwhile (log lines, the tokio side's
/// records) is moved on by the lead its cycle last set, so that it falls in its place on
/// the run's timeline, and what comes after the run after its end. Zero until set: in
/// wall time a [`LeadClock`] is its [`LogClock`].
#[derive(Clone, Debug, Default)]
pub struct Lead(Arc<AtomicU64>);

impl Lead {
    /// The simulation's clock is now `lead` ahead of the wall clock.
    pub fn set(&self, lead: Duration) {
        self.0.store(
            lead.as_nanos().min(u128::from(u64::MAX)) as u64,
            Ordering::Relaxed,
        );
    }

    /// The lead last set.
    pub fn get(&self) -> Duration {
        Duration::from_nanos(self.0.load(Ordering::Relaxed))
    }
}

/// A [`LogClock`] for wall-clock instants, moved on by a simulation's [`Lead`].
#[derive(Clone, Debug)]
pub struct LeadClock {
    clock: LogClock,
    lead: Lead,
}

impl LeadClock {
    /// `clock`, moved on by `lead`.
    pub fn new(clock: LogClock, lead: Lead) -> Self {
        Self { clock, lead }
    }

    /// The wall-clock instant `t` on the log's timeline \[ns since the Unix epoch\].
    pub fn ns(&self, t: Instant) -> u64 {
        self.clock.ns(t) + self.lead.get().as_nanos() as u64
    }

    /// The lead it moves by (for the simulation to set).
    pub fn lead(&self) -> &Lead {
        &self.lead
    }
}
