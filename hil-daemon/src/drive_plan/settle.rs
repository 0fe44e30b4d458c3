//! What a drive keeps as it is: the plan's writes against what is known of each object's
//! access and limits (the EDS's, or learnt from a write the drive refused at bring-up).
//!
//! A write the drive would refuse is not made: where the drive holds the wanted value
//! already, it is dropped (said); the interpolation period adapts its value to a read-only
//! exponent; a supervision object (0x1016, 0x1017, a TPDO's event timer) the drive will
//! not take falls back as for a drive without it; anything else makes the drive unusable,
//! naming both values.

use super::*;

/// Why a planned write cannot be made.
enum Refusal {
    /// Read-only, holding `have` (`None`: not known).
    ReadOnly { have: Option<i64> },
    /// Outside the limits the drive takes.
    Limits { low: Option<i64>, high: Option<i64> },
}

impl Refusal {
    fn words(&self, w: &PlannedWrite) -> String {
        let at = format!("0x{:04X}:{:02X}", w.index, w.sub);
        let want = show(&w.value);
        match self {
            Self::ReadOnly { have: Some(h) } => {
                format!("{at} is read-only at {}, not {want}", shown(w, *h))
            }
            Self::ReadOnly { have: None } => format!("{at} is read-only, and {want} is wanted"),
            Self::Limits { low, high } => {
                let takes = match (low, high) {
                    (Some(l), Some(h)) => format!("{}..{}", shown(w, *l), shown(w, *h)),
                    (Some(l), None) => format!("at least {}", shown(w, *l)),
                    (None, Some(h)) => format!("at most {}", shown(w, *h)),
                    (None, None) => "no value".to_owned(),
                };
                format!("{at} takes {takes}, not {want}")
            }
        }
    }
}

/// `v` as the write's value would show it (hex for unsigned, decimal for signed).
fn shown(w: &PlannedWrite, v: i64) -> String {
    Value::from_i64(w.value.data_type(), v).map_or_else(|| v.to_string(), |v| show(&v))
}

/// Why the drive would refuse `w`, from what is known of its object.
fn refusal(facts: &DriveFacts, w: &PlannedWrite) -> Option<Refusal> {
    let f = facts.entries.get(&(w.index, w.sub))?;
    if f.writable == Some(false) {
        return Some(Refusal::ReadOnly { have: f.value });
    }
    let v = w.value.as_i64()?;
    let outside = f.low.is_some_and(|l| v < l) || f.high.is_some_and(|h| v > h);
    outside.then_some(Refusal::Limits {
        low: f.low,
        high: f.high,
    })
}

/// The plan's writes settled against what the drive takes.
pub(super) fn settle(input: &PlanInput<'_>, facts: &DriveFacts, p: &mut Plan) {
    let writes = std::mem::take(&mut p.writes);
    let mut kept = Vec::with_capacity(writes.len());
    for w in writes {
        let Some(why) = refusal(facts, &w) else {
            kept.push(w);
            continue;
        };
        let holds =
            matches!(why, Refusal::ReadOnly { have: Some(h) } if Some(h) == w.value.as_i64());
        if holds {
            p.kept.push(format!(
                "0x{:04X}:{:02X} is read-only and holds {} already: not written",
                w.index,
                w.sub,
                show(&w.value)
            ));
        } else if (w.index, w.sub) == (index::INTERPOLATION_PERIOD, 2) {
            interpolation_exponent(input, facts, &why, &w, &mut kept, p);
        } else if let Some(fallback) = supervision(&w) {
            if w.index == index::PRODUCER_HEARTBEAT {
                p.drive_heartbeat = false;
            }
            p.fallbacks.push(format!("{}: {fallback}", why.words(&w)));
        } else {
            p.missing.push(format!(
                "{} ({}): the bring-up cannot go on without it",
                why.words(&w),
                w.why
            ));
        }
    }
    p.writes = kept;
}

/// What the daemon does without a supervision object's write; `None` for another object.
fn supervision(w: &PlannedWrite) -> Option<&'static str> {
    match (w.index, w.sub) {
        (index::CONSUMER_HEARTBEAT, _) => Some(
            "the drive does not watch the daemon's heartbeat (its SYNC-loss reaction stops it if the daemon dies)",
        ),
        (index::PRODUCER_HEARTBEAT, 0) => {
            Some("the drive's heartbeat is not watched (the daemon watches its TPDOs)")
        }
        (i, 5) if (0x1800..=0x19FF).contains(&i) => {
            Some("the TPDO keeps its event timer (it is also sent on that timer)")
        }
        _ => None,
    }
}

/// A read-only (or limited) 0x60C2:02: the drive's exponent kept, 0x60C2:01 scaled to it
/// so that the interpolation period stays the SYNC period; refused where no UNSIGNED8 value
/// gives the period at that exponent.
fn interpolation_exponent(
    input: &PlanInput<'_>,
    facts: &DriveFacts,
    why: &Refusal,
    w: &PlannedWrite,
    kept: &mut [PlannedWrite],
    p: &mut Plan,
) {
    let exponent = facts
        .value(index::INTERPOLATION_PERIOD, 2)
        .and_then(|e| i8::try_from(e).ok());
    let value = exponent.and_then(|e| value_at(input.period_us, e));
    let sub1 = kept
        .iter_mut()
        .find(|k| (k.index, k.sub) == (index::INTERPOLATION_PERIOD, 1));
    match (exponent, value, sub1) {
        (Some(e), Some(v), Some(sub1)) => {
            sub1.value = Value::U8(v);
            sub1.why = format!("interpolation period = SYNC period, at the drive's exponent {e}");
            p.fallbacks.push(format!(
                "{}: 0x60C2:01 = {v} instead ({v} x 10^{e} s = the SYNC period of {} us)",
                why.words(w),
                input.period_us
            ));
        }
        _ => p.missing.push(format!(
            "{}: the SYNC period of {} us is no UNSIGNED8 value at exponent {}, so the interpolation period cannot be the SYNC period (choose cycle.period_us to fit)",
            why.words(w),
            input.period_us,
            exponent.map_or_else(|| "unknown".to_owned(), |e| e.to_string())
        )),
    }
}

/// The 0x60C2:01 value that gives `period_us` at exponent `e`, if an UNSIGNED8 does.
fn value_at(period_us: u32, e: i8) -> Option<u8> {
    let shift = i32::from(e) + 6;
    let v = if shift >= 0 {
        let d = 10u64.checked_pow(shift as u32)?;
        (u64::from(period_us) % d == 0).then(|| u64::from(period_us) / d)?
    } else {
        u64::from(period_us).checked_mul(10u64.checked_pow((-shift) as u32)?)?
    };
    u8::try_from(v).ok()
}

#[cfg(test)]
mod tests {
    use super::value_at;

    #[test]
    fn the_interpolation_value_at_an_exponent() {
        assert_eq!(value_at(1000, -3), Some(1));
        assert_eq!(value_at(1000, -4), Some(10));
        assert_eq!(value_at(1000, -6), None); // 1000 > 255
        assert_eq!(value_at(250, -5), Some(25));
        assert_eq!(value_at(1500, -3), None); // 1.5 ms is no whole number of ms
        assert_eq!(value_at(1000, -7), None);
        assert_eq!(value_at(2_000_000, 0), Some(2));
    }
}
