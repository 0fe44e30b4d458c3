//! SYNC and heartbeats: the SYNC period (0x1006, 0x60C2), no synchronous window, the
//! drive's heartbeat and its watch of the daemon's.

use super::*;

/// The SYNC period: 0x1006, and 0x60C2 wherever the drive has it; the drive consumes
/// the SYNC whoever produces it (a follower's period is the producer's, checked at
/// bring-up).
pub(super) fn sync_period(input: &PlanInput<'_>, facts: &DriveFacts, p: &mut Plan) {
    let has_1006 = facts.has(index::CYCLE_PERIOD, 0);
    let has_60c2 =
        facts.has(index::INTERPOLATION_PERIOD, 1) && facts.has(index::INTERPOLATION_PERIOD, 2);
    if has_1006 {
        p.write(
            index::CYCLE_PERIOD,
            0,
            Value::U32(input.period_us),
            "SYNC period",
        );
    }
    if has_60c2 {
        match profile::interpolation_period(input.period_us) {
            Some((v, e)) => {
                p.write(
                    index::INTERPOLATION_PERIOD,
                    1,
                    Value::U8(v),
                    "interpolation period = SYNC period",
                );
                p.write(
                    index::INTERPOLATION_PERIOD,
                    2,
                    Value::I8(e),
                    "interpolation period = SYNC period",
                );
                if !has_1006 {
                    p.fallbacks.push(format!(
                        "no 0x1006 communication cycle period: the SYNC period goes to 0x60C2 as {v} x 10^{e} s"
                    ));
                }
            }
            None => p.warnings.push(format!(
                "cycle.period_us = {} cannot be written to 0x60C2 (UNSIGNED8 value x 10^n s)",
                input.period_us
            )),
        }
    }
    if !has_1006 && !has_60c2 {
        p.warnings
            .push("neither 0x1006 nor 0x60C2: the drive is not told the SYNC period".into());
    }
}

/// No synchronous window: a drive discards a synchronous RPDO that comes later after
/// SYNC than 0x1007 (0: no window) and holds the command before, silently. A cycle's
/// command goes out once the feedback is in, the safe stop's just before the next SYNC
/// (to act at it), a period after the last: any window would drop some, the safe stop's
/// first. So none.
pub(super) fn sync_window(input: &PlanInput<'_>, facts: &DriveFacts, p: &mut Plan) {
    if let Some(window) = facts.value(index::SYNC_WINDOW, 0)
        && window != 0
    {
        if facts.writable(index::SYNC_WINDOW, 0) == Some(false) {
            p.warnings.push(format!(
                "0x1007 synchronous window {window} us is read-only: the drive discards a command that comes later after SYNC, as the safe stop's do (just before the next SYNC, {} us after the last)",
                input.period_us
            ));
        } else {
            p.write(
                index::SYNC_WINDOW,
                0,
                Value::U32(0),
                &format!(
                    "no synchronous window (was {window} us): the safe stop's command comes just before the next SYNC"
                ),
            );
        }
    }
}

/// The drive's heartbeat (0x1017), watched by the daemon, and the drive's watch of the
/// daemon's (0x1016).
pub(super) fn heartbeats(input: &PlanInput<'_>, facts: &DriveFacts, p: &mut Plan) {
    if facts.has(index::PRODUCER_HEARTBEAT, 0) {
        p.write(
            index::PRODUCER_HEARTBEAT,
            0,
            Value::U16(input.drive_heartbeat_ms),
            "the drive's heartbeat, watched by the daemon",
        );
    } else {
        p.drive_heartbeat = false;
        p.warnings.push(
            "no 0x1017 producer heartbeat: the daemon watches the drive by its TPDOs only".into(),
        );
    }
    if let Some(sub) = consumer_entry(input, facts, p) {
        let entry = ConsumerEntry {
            node: input.master,
            timeout: std::time::Duration::from_millis(u64::from(input.master_heartbeat_ms) * 3),
        };
        p.write(
            index::CONSUMER_HEARTBEAT,
            sub,
            Value::U32(entry.to_u32()),
            "the drive watches the daemon's heartbeat",
        );
    } else {
        p.warnings.push(
            "no 0x1016 consumer heartbeat: the drive cannot watch the master (only its SYNC-loss reaction stops it if the daemon dies)"
                .into(),
        );
    }
}

/// The 0x1016 entry the daemon's watch goes into, if the drive has one: the entry that
/// watches the master's node already, else the first unused one, else sub 1, whose
/// watch it replaces (a warning). Another master the drive goes on watching is a warning
/// too: the drive reacts to its loss as well.
fn consumer_entry(input: &PlanInput<'_>, facts: &DriveFacts, p: &mut Plan) -> Option<u8> {
    let count = facts
        .value(index::CONSUMER_HEARTBEAT, 0)
        .map_or(1, |n| n.clamp(1, 127) as u8);
    let entries: Vec<(u8, Option<ConsumerEntry>)> = (1..=count)
        .filter(|&sub| facts.has(index::CONSUMER_HEARTBEAT, sub))
        .map(|sub| {
            let e = facts
                .value(index::CONSUMER_HEARTBEAT, sub)
                .and_then(|v| ConsumerEntry::from_u32(v as u32));
            (sub, e)
        })
        .collect();
    let ours = |e: &Option<ConsumerEntry>| e.is_some_and(|e| e.node == input.master);
    let sub = entries
        .iter()
        .find(|(_, e)| ours(e))
        .or_else(|| entries.iter().find(|(_, e)| e.is_none()))
        .or(entries.first())?
        .0;
    for (s, e) in &entries {
        let Some(e) = e.filter(|e| e.node != input.master) else {
            continue;
        };
        p.warnings.push(if *s == sub {
            format!(
                "0x1016 has no free entry: sub {s}'s watch of node {}'s heartbeat is replaced by the daemon's",
                e.node
            )
        } else {
            format!(
                "the drive also watches node {}'s heartbeat (0x1016:{s:02X}, {} ms): it reacts to that master's loss too",
                e.node,
                e.timeout.as_millis()
            )
        });
    }
    Some(sub)
}
