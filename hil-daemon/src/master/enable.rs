//! Into operation: the mode of operation confirmed, the CiA 402 state machine walked.

use super::*;

/// A 0x6061 value and its mode, as the messages show it: `0 (no mode)`.
pub(crate) fn mode_shown(code: i8) -> String {
    let name = Mode::from_code(code).map_or_else(|| "reserved".into(), |m| m.to_string());
    format!("{code} ({name})")
}

/// Reads 0x6061 until it shows cyclic synchronous torque, at most `timeout`: a drive may
/// take seconds to change mode (ARCHITECTURE.md, Real drives), and shows the old mode or a
/// manufacturer's own meanwhile.
pub(super) async fn confirm_mode(
    sdo: &mut Sdo<'_>,
    node: NodeId,
    timeout: Duration,
) -> Result<(), BringUpError> {
    let asked = Instant::now();
    let mut shown = Vec::new();
    loop {
        let display = sdo.read_uint(0x6061, 0, 1).await? as u8 as i8;
        if display == Mode::CyclicSyncTorque.code() {
            if !shown.is_empty() {
                let meanwhile: Vec<String> = shown.iter().map(|c| mode_shown(*c)).collect();
                tracing::info!(
                    "node {node} confirmed cyclic synchronous torque in 0x6061 after {:.3} s (it showed {} meanwhile)",
                    asked.elapsed().as_secs_f64(),
                    meanwhile.join(", then ")
                );
            }
            return Ok(());
        }
        if shown.last() != Some(&display) {
            shown.push(display);
        }
        let waited = asked.elapsed();
        if waited >= timeout {
            return Err(BringUpError::ModeNotConfirmed {
                node,
                display,
                waited,
            });
        }
        tokio::time::sleep(STOP_POLL.min(timeout - waited)).await;
    }
}

/// Steps the drive towards `target` by controlword writes, confirming the statusword at
/// each step, each within `timeout`.
pub async fn walk_to(
    sdo: &mut Sdo<'_>,
    target: Target,
    timeout: Duration,
) -> Result<(), BringUpError> {
    let start = Instant::now();
    let mut last_cmd = None;
    loop {
        let sw = sdo.read_uint(0x6041, 0, 2).await? as u16;
        let state = State::from_statusword(sw);
        let Some(current) = state else {
            return Err(BringUpError::Transition {
                target,
                waited: start.elapsed(),
                state: "an undefined state".into(),
                statusword: sw,
            });
        };
        match cia402::next_command(current, target) {
            None if current == target.state() => return Ok(()),
            cmd => {
                if start.elapsed() > timeout {
                    return Err(BringUpError::Transition {
                        target,
                        waited: timeout,
                        state: current.to_string(),
                        statusword: sw,
                    });
                }
                if let Some(cmd) = cmd
                    && last_cmd != Some((cmd, current))
                {
                    if cmd == Command::FaultReset {
                        sdo.write(0x6040, 0, &Value::U16(0)).await?;
                    }
                    sdo.write(0x6040, 0, &Value::U16(cmd.controlword())).await?;
                    last_cmd = Some((cmd, current));
                } else {
                    tokio::time::sleep(Duration::from_millis(2)).await;
                }
            }
        }
    }
}
