//! A follower's watch on the SYNC it follows: its period checked at the bring-up and at
//! every SYNC of the run.

use std::time::{Duration, Instant};

/// How far the period of the SYNC a follower paced by the wall clock hears may be from
/// `cycle.period_us`, relative. A producer at another period is another setup (gains
/// designed for 1 ms at 1.25 or 2 ms); a PC producer's jitter does not move the median.
pub const SYNC_PERIOD_TOLERANCE: f64 = 0.1;

/// The median of `intervals` between a followed SYNC's arrivals (reordered in place), and
/// whether it is off `period` by more than [`SYNC_PERIOD_TOLERANCE`] (no intervals at all
/// are off): the check of a follower's SYNC at its bring-up, and the cycle's all through
/// the run.
///
/// The median is not moved by jitter, nor by a period the producer skipped now and then.
/// Of an even number it is the mean of the two middle intervals: a second producer at the
/// period, beside the first, makes every other interval short (x and the period less x,
/// for any phase x), and that mean half the period. So the callers pass an even number.
pub fn followed_period(intervals: &mut [Duration], period: Duration) -> (Duration, bool) {
    if intervals.is_empty() {
        return (Duration::ZERO, true);
    }
    let even = intervals.len().is_multiple_of(2);
    let (below, &mut upper, _) = intervals.select_nth_unstable(intervals.len() / 2);
    let lower = match below.iter().max() {
        Some(&l) if even => l,
        _ => upper,
    };
    let measured = (lower + upper) / 2;
    let off = (measured.as_secs_f64() / period.as_secs_f64() - 1.0).abs();
    (measured, off > SYNC_PERIOD_TOLERANCE)
}

/// Intervals between a followed SYNC's arrivals whose median the cycle checks, at each
/// SYNC: a changed period stops the run at the 32nd interval at the new period; a second
/// producer at the period beside the followed one, within 64. What passes (31 intervals
/// among 64 at most) does not: skipped periods, stalls of either host, or the burst of a
/// producer that caught up after one (in a loaded test run, sixteen intervals were not
/// enough: such a burst stopped runs in their first cycles).
pub const FOLLOWED_INTERVALS: usize = 64;

/// A realtime follower's watch on the SYNC it follows, all through the run: the check the
/// bring-up made before the drive was enabled ([`followed_period`]), on the
/// last [`FOLLOWED_INTERVALS`] intervals. A producer that changed its period, or a second
/// producer beside it, would run the gains at a period they were not designed for (at
/// 10 ms, experiment 2's gains are unstable in every partition).
#[derive(Debug)]
pub(super) struct FollowedSync {
    period: Duration,
    last: Option<Instant>,
    intervals: [Duration; FOLLOWED_INTERVALS],
    /// Intervals seen so far.
    seen: usize,
}

impl FollowedSync {
    pub(super) fn new(period: Duration) -> Self {
        Self {
            period,
            last: None,
            intervals: [Duration::ZERO; FOLLOWED_INTERVALS],
            seen: 0,
        }
    }

    /// A SYNC arrived at `at`: the median of the last intervals, if it is off the period.
    pub(super) fn heard(&mut self, at: Instant) -> Option<Duration> {
        let last = self.last.replace(at)?;
        self.intervals[self.seen % FOLLOWED_INTERVALS] = at.saturating_duration_since(last);
        self.seen += 1;
        if self.seen < FOLLOWED_INTERVALS {
            return None;
        }
        let mut sorted = self.intervals;
        let (measured, off) = followed_period(&mut sorted, self.period);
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
