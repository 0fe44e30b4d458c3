//! The watches on every frame the cycle reads: is the run still the drive's sole master?
//! The drive's reboot, another master's NMT commands, SYNCs, setpoints and SDO writes, a
//! followed SYNC's period, and the controller's error frames.

use std::time::Instant;

use can_protocol::CanFrame;
use can_protocol::bus::ErrorClass;
use can_protocol::cob::{self, SYNC};
use can_protocol::heartbeat::Heartbeat;
use can_protocol::nmt::{NmtCommand, NmtMessage, NmtState};
use can_protocol::sdo::SdoRequest;

use super::StopCause;
use super::follow::FOLLOWED_INTERVALS;
use super::io::Loop;
use crate::log::DriveStateRecord;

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

impl Loop<'_> {
    /// The controller's error frames since the last look: counted, logged, and bus-off
    /// (or error-passive, if configured) ends the run.
    pub(super) fn poll_errors(&mut self) {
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
    pub(super) fn watch_control(&mut self, f: &CanFrame, at: Instant) {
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
}

#[cfg(test)]
mod tests {
    use super::*;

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
}
