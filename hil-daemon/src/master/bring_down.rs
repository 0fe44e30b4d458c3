//! Out of operation by SDO: a drive brought down to a disabled state, and released from
//! its watch of the daemon's heartbeat.

use super::*;

/// Quick stop if the drive is enabled (with `quick_stop_first`), then disable voltage, each
/// step confirmed in 0x6041 (read until it shows: a drive may take a transition a while
/// after its controlword, to engage its brake), all within `timeout` (the first half for
/// the quick stop, as in the cycle's safe stop).
pub(crate) async fn bring_down(
    sdo: &mut Sdo<'_>,
    timeout: Duration,
    quick_stop_first: bool,
) -> Left {
    let start = Instant::now();
    let quick_stop_until = start
        + if quick_stop_first {
            timeout / 2
        } else {
            Duration::ZERO
        };
    let mut sent = None;
    loop {
        let sw = match sdo.read_uint(0x6041, 0, 2).await {
            Ok(v) => v as u16,
            Err(e) => return Left::Unconfirmed(e.to_string()),
        };
        let state = State::from_statusword(sw);
        let quick = Instant::now() < quick_stop_until;
        let cmd = match state {
            Some(s @ (State::SwitchOnDisabled | State::NotReadyToSwitchOn | State::Fault)) => {
                return Left::Disabled {
                    state: s,
                    statusword: sw,
                };
            }
            Some(State::OperationEnabled) if quick => Some(Command::QuickStop),
            // Its quick stop (0x605A) under way, or its fault reaction.
            Some(State::QuickStopActive) if quick => None,
            Some(State::FaultReactionActive) => None,
            _ => Some(Command::DisableVoltage),
        };
        if start.elapsed() > timeout {
            let state = state.map_or_else(|| "an undefined state".to_owned(), |s| s.to_string());
            return Left::Unconfirmed(format!(
                "still in {state} (statusword 0x{sw:04X}) after {timeout:?}"
            ));
        }
        match cmd {
            Some(c) if sent != Some((c, state)) => {
                if let Err(e) = sdo.write(0x6040, 0, &Value::U16(c.controlword())).await {
                    return Left::Unconfirmed(e.to_string());
                }
                sent = Some((c, state));
            }
            _ => tokio::time::sleep(Duration::from_millis(2)).await,
        }
    }
}

/// After a run whose safe stop the drive confirmed: it no longer watches the daemon's
/// heartbeat (the plan's entry `sub` of 0x1016 = 0, read back), which ends with the run.
/// A drive that outlives the run would otherwise take the end for a lost master a few
/// heartbeat periods later: EMCY 0x8130, its fault reaction, an entry in its error
/// history, after every run.
/// Returns whether it was released.
pub async fn release(sdo: &mut Sdo<'_>, node: NodeId, sub: u8) -> bool {
    match sdo.write_checked(0x1016, sub, &Value::U32(0)).await {
        Ok(()) => {
            tracing::info!(
                "node {node} released: it no longer watches the daemon's heartbeat (0x1016:{sub:02X} = 0), which ends with the run"
            );
            true
        }
        Err(e) => {
            tracing::warn!(
                "node {node} still watches the daemon's heartbeat, which ends with the run, and will react to it as to a lost master: {e}"
            );
            false
        }
    }
}
