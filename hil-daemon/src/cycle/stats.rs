//! The cycle's statistics: timing series in constant memory, and the run's summary.

use std::time::Instant;

use can_protocol::cia402::State;
use serde::Serialize;

use super::StopCause;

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
pub(super) struct Samples {
    hist: hdrhistogram::Histogram<u64>,
    min: f64,
    max: f64,
    count: u64,
}

impl Samples {
    pub(super) fn new() -> Self {
        Self {
            hist: hdrhistogram::Histogram::new_with_bounds(1, 100_000_000_000, 3)
                .unwrap_or_else(|_| unreachable!("valid bounds")),
            min: f64::INFINITY,
            max: f64::NEG_INFINITY,
            count: 0,
        }
    }
    pub(super) fn push(&mut self, us: f64) {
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
    pub(super) fn stats(&mut self) -> Stats {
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

/// The reports' line for `late` late SYNCs ([`CycleSummary::late_syncs`]); none for none.
pub fn late_syncs_line(late: u64) -> Option<String> {
    (late > 0).then(|| {
        format!(
            "late SYNCs {late}: the modeled bus was still carrying earlier frames when their period began (the period is too short for a cycle's frames on that bus)\n"
        )
    })
}
