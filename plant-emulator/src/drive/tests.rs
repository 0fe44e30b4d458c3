//! The drive driven only through frames, as a master on a bus would drive it.

use std::time::{Duration, Instant};

use can_protocol::cia402::State;
use can_protocol::emcy::{self, Emcy};
use can_protocol::heartbeat::Heartbeat;
use can_protocol::nmt::{NmtCommand, NmtMessage, NmtState};
use can_protocol::sdo::{SdoAbortCode, SdoClient, SdoError};
use can_protocol::{CanFrame, NodeId};

use super::*;
use crate::params::PlantParams;

const PERIOD: Duration = Duration::from_millis(1);

struct Master {
    drive: Drive,
    now: Instant,
    client: SdoClient,
    /// Every frame the drive sent, in order.
    log: Vec<CanFrame>,
}

impl Master {
    fn new() -> Self {
        Self::with(EmulatorConfig::default())
    }

    fn with(emu: EmulatorConfig) -> Self {
        let drive = Drive::new(PlantParams::paper(), DriveConfig::default(), emu, 1000);
        let now = Instant::now();
        let mut m = Self {
            drive,
            now,
            client: SdoClient::new(NodeId::new(1).unwrap(), Duration::from_millis(100)),
            log: Vec::new(),
        };
        m.drive.boot(now);
        m.collect();
        m
    }

    fn collect(&mut self) -> Vec<CanFrame> {
        let out: Vec<CanFrame> = self.drive.take_output().collect();
        self.log.extend(&out);
        out
    }

    fn send(&mut self, f: CanFrame) -> Vec<CanFrame> {
        self.drive.on_frame(&f, self.now);
        self.collect()
    }

    fn sdo(&mut self, first: CanFrame) -> Result<Vec<u8>, SdoError> {
        let mut req = first;
        loop {
            let out = self.send(req);
            let resp = out
                .into_iter()
                .find(|f| f.standard_id() == Some(0x581))
                .expect("SDO response");
            let step = self.client.on_frame(&resp, self.now).expect("step");
            if let Some(done) = step.done {
                return done;
            }
            req = step.send.expect("next request");
        }
    }

    fn read(&mut self, index: u16, sub: u8) -> Result<Vec<u8>, SdoError> {
        let f = self.client.upload(index, sub, self.now).unwrap();
        self.sdo(f)
    }

    fn write(&mut self, index: u16, sub: u8, data: &[u8]) -> Result<(), SdoError> {
        let f = self.client.download(index, sub, data, self.now).unwrap();
        self.sdo(f).map(|_| ())
    }

    fn abort(&mut self, index: u16, sub: u8, data: &[u8]) -> SdoAbortCode {
        match self.write(index, sub, data) {
            Err(SdoError::Aborted { code, .. }) => code,
            other => panic!("0x{index:04X}:{sub}: expected an abort, got {other:?}"),
        }
    }

    fn nmt(&mut self, command: NmtCommand) -> Vec<CanFrame> {
        self.send(
            NmtMessage {
                command,
                target: NodeId::new(1).ok(),
            }
            .encode(),
        )
    }

    fn sync(&mut self) -> Vec<CanFrame> {
        self.now += PERIOD;
        self.drive.poll(self.now);
        self.collect();
        self.send(CanFrame::standard(0x080, &[]))
    }

    fn rpdo(&mut self, controlword: u16, torque_permille: i16) {
        let [c0, c1] = controlword.to_le_bytes();
        let [t0, t1] = torque_permille.to_le_bytes();
        self.send(CanFrame::standard(0x201, &[c0, c1, t0, t1]));
    }

    /// Statusword and torque actual from the TPDO1 in `frames`.
    fn tpdo1(frames: &[CanFrame]) -> (u16, i32, i16) {
        let f = frames
            .iter()
            .find(|f| f.standard_id() == Some(0x181))
            .expect("TPDO1");
        let d = f.data();
        (
            u16::from_le_bytes([d[0], d[1]]),
            i32::from_le_bytes([d[2], d[3], d[4], d[5]]),
            i16::from_le_bytes([d[6], d[7]]),
        )
    }

    /// Boot to operation enabled in CST the way the daemon does.
    fn enable(&mut self) {
        self.write(0x6060, 0, &[10]).unwrap();
        self.nmt(NmtCommand::Start);
        for cw in [0x06, 0x07, 0x0F] {
            self.rpdo(cw, 0);
            self.sync();
        }
        assert_eq!(self.drive.state(), State::OperationEnabled);
    }

    fn emcy_codes(&self) -> Vec<u16> {
        self.log
            .iter()
            .filter_map(|f| Emcy::decode(f).ok())
            .map(|e| e.error_code)
            .collect()
    }
}

#[test]
fn boot_up_and_nmt_transitions() {
    let mut m = Master::new();
    assert_eq!(m.log, [CanFrame::standard(0x701, &[0x00])]);
    assert_eq!(m.drive.nmt_state(), NmtState::PreOperational);
    m.write(0x1017, 0, &100u16.to_le_bytes()).unwrap();
    m.now += Duration::from_millis(100);
    m.drive.poll(m.now);
    assert_eq!(m.collect(), [CanFrame::standard(0x701, &[0x7F])]);
    m.nmt(NmtCommand::Start);
    assert_eq!(m.drive.nmt_state(), NmtState::Operational);
    m.now += Duration::from_millis(100);
    m.drive.poll(m.now);
    assert_eq!(m.collect(), [CanFrame::standard(0x701, &[0x05])]);
    m.nmt(NmtCommand::Stop);
    assert_eq!(m.drive.nmt_state(), NmtState::Stopped);
    m.nmt(NmtCommand::EnterPreOperational);
    assert_eq!(m.drive.nmt_state(), NmtState::PreOperational);
    // Reset communication: boot-up again, communication objects back to their defaults.
    let out = m.nmt(NmtCommand::ResetCommunication);
    assert!(out.contains(&CanFrame::standard(0x701, &[0x00])));
    assert_eq!(m.read(0x1017, 0).unwrap(), [0, 0]);
    // Stopped: SDO is not served (CiA 301: only NMT and heartbeat in stopped).
    assert_eq!(
        Heartbeat::decode(&CanFrame::standard(0x701, &[0x04]))
            .unwrap()
            .state,
        NmtState::Stopped
    );
}

#[test]
fn identity_and_strings_by_sdo() {
    let mut m = Master::new();
    assert_eq!(m.read(0x1000, 0).unwrap(), 0x0002_0192u32.to_le_bytes());
    assert_eq!(m.read(0x6502, 0).unwrap(), 0x0000_0200u32.to_le_bytes());
    // Segmented upload of the device name.
    assert_eq!(
        m.read(0x1008, 0).unwrap(),
        b"hil-can emulated CiA 402 drive"
    );
    assert_eq!(m.read(0x1018, 0).unwrap(), [4]);
    assert!(
        String::from_utf8(m.read(0x100A, 0).unwrap())
            .unwrap()
            .starts_with("plant-emulator")
    );
}

#[test]
fn every_sdo_abort_case_a_real_drive_gives() {
    let mut m = Master::new();
    assert_eq!(m.abort(0x2222, 0, &[1]), SdoAbortCode::NoObject);
    assert_eq!(m.abort(0x6040, 5, &[1, 0]), SdoAbortCode::NoSubindex);
    assert_eq!(m.abort(0x6041, 0, &[1, 0]), SdoAbortCode::ReadOnly);
    assert_eq!(m.abort(0x1000, 0, &[0; 4]), SdoAbortCode::ReadOnly);
    assert_eq!(m.abort(0x6071, 0, &[1]), SdoAbortCode::LengthTooLow);
    assert_eq!(m.abort(0x6071, 0, &[1, 2, 3]), SdoAbortCode::LengthTooHigh);
    assert_eq!(
        m.abort(0x605A, 0, &9i16.to_le_bytes()),
        SdoAbortCode::ValueTooHigh
    );
    assert_eq!(
        m.abort(0x6007, 0, &(-1i16).to_le_bytes()),
        SdoAbortCode::ValueTooLow
    );
    // A mode the drive does not implement (CSP) is refused, not accepted.
    assert_eq!(m.abort(0x6060, 0, &[8]), SdoAbortCode::InvalidValue);
    // Not mappable: rated torque into RPDO1 (after disabling it and clearing its map).
    m.write(0x1400, 1, &0x8000_0201u32.to_le_bytes()).unwrap();
    m.write(0x1600, 0, &[0]).unwrap();
    assert_eq!(
        m.abort(0x1600, 1, &0x6076_0020u32.to_le_bytes()),
        SdoAbortCode::NotMappable
    );
    // Mapping while the PDO is valid.
    assert_eq!(m.abort(0x1A00, 0, &[0]), SdoAbortCode::UnsupportedAccess);
    // Refused in this device state: PDO parameters in operational.
    m.nmt(NmtCommand::Start);
    assert_eq!(
        m.abort(0x1801, 1, &0xC000_0281u32.to_le_bytes()),
        SdoAbortCode::DeviceState
    );
    assert_eq!(m.read(0x6041, 0).map(|v| v.len()), Ok(2));
}

#[test]
fn remapping_in_pre_operational_changes_what_is_sent() {
    let mut m = Master::new();
    // TPDO2: velocity actual -> torque actual + statusword (the remapping procedure).
    m.write(0x1801, 1, &0xC000_0281u32.to_le_bytes()).unwrap();
    m.write(0x1A01, 0, &[0]).unwrap();
    m.write(0x1A01, 1, &0x6077_0010u32.to_le_bytes()).unwrap();
    m.write(0x1A01, 2, &0x6041_0010u32.to_le_bytes()).unwrap();
    m.write(0x1A01, 0, &[2]).unwrap();
    m.write(0x1801, 1, &0x4000_0281u32.to_le_bytes()).unwrap();
    m.nmt(NmtCommand::Start);
    let out = m.sync();
    let t2 = out
        .iter()
        .find(|f| f.standard_id() == Some(0x281))
        .expect("TPDO2");
    assert_eq!(t2.dlc(), 4);
    assert_eq!(
        u16::from_le_bytes([t2.data()[2], t2.data()[3]]) & 0x4F,
        0x40,
        "statusword: switch on disabled"
    );
    assert_eq!(m.abort(0x1A01, 0, &[0]), SdoAbortCode::DeviceState);
}

#[test]
fn enable_sequence_into_operation_enabled_in_cst() {
    let mut m = Master::new();
    m.write(0x6060, 0, &[10]).unwrap();
    assert_eq!(m.read(0x6061, 0).unwrap(), [10]);
    m.nmt(NmtCommand::Start);
    let mut states = Vec::new();
    for cw in [0x06, 0x07, 0x0F] {
        m.rpdo(cw, 0);
        let out = m.sync();
        states.push(State::from_statusword(Master::tpdo1(&out).0));
    }
    assert_eq!(
        states,
        [
            Some(State::ReadyToSwitchOn),
            Some(State::SwitchedOn),
            Some(State::OperationEnabled)
        ]
    );
}

#[test]
fn a_torque_sent_after_sync_k_acts_from_sync_k_plus_1() {
    let mut m = Master::new();
    m.enable();
    let before = m.drive.plant().torque();
    m.rpdo(0x0F, 200); // 20 % of 10 Nm, sent after SYNC k
    assert_eq!(m.drive.plant().torque(), before, "not before SYNC k+1");
    let pos_before = m.drive.truth().q_m;
    let out = m.sync(); // SYNC k+1
    assert!((m.drive.plant().torque() - 2.0).abs() < 1e-12);
    assert_eq!(Master::tpdo1(&out).2, 200);
    // The sample at SYNC k+1 was taken before the new torque acted.
    assert_eq!(m.drive.truth().q_m, pos_before);
    m.rpdo(0x0F, 200);
    m.sync();
    assert!(
        m.drive.truth().q_m > pos_before,
        "moves during the period after SYNC k+1"
    );
}

#[test]
fn torque_is_clamped_to_max_torque() {
    let mut m = Master::new();
    m.write(0x6072, 0, &500u16.to_le_bytes()).unwrap();
    m.enable();
    m.rpdo(0x0F, 2000);
    let out = m.sync();
    assert_eq!(Master::tpdo1(&out).2, 500);
}

#[test]
fn quick_stop_zeroes_torque_and_ends_switch_on_disabled() {
    let mut m = Master::new();
    m.enable();
    for _ in 0..50 {
        m.rpdo(0x0F, 300);
        m.sync();
    }
    assert!(m.drive.truth().qdot_m.abs() > 0.0);
    m.rpdo(0x02, 300);
    m.sync();
    assert_eq!(m.drive.state(), State::QuickStopActive);
    assert_eq!(m.drive.plant().torque(), 0.0);
    for _ in 0..2000 {
        m.rpdo(0x02, 300);
        m.sync();
        if m.drive.state() == State::SwitchOnDisabled {
            break;
        }
    }
    assert_eq!(m.drive.state(), State::SwitchOnDisabled);
}

#[test]
fn every_consumer_heartbeat_entry_is_watched() {
    // maxon's EPOS4 has two 0x1016 entries: the daemon's watch may be in the second.
    let mut emu = EmulatorConfig {
        sync_loss_periods: 10_000,
        eds: Some(
            concat!(
                env!("CARGO_MANIFEST_DIR"),
                "/../tests/fixtures/eds/maxon-epos4-50-5.eds"
            )
            .into(),
        ),
        ..EmulatorConfig::default()
    };
    emu.load_eds(std::path::Path::new(".")).unwrap();
    let mut m = Master::with(emu);
    assert_eq!(m.read(0x1016, 0).unwrap(), [2]);
    // A PLC (node 10) in the first entry, the master (0x7F) in the second, 50 ms each.
    m.write(0x1016, 1, &0x000A_0032u32.to_le_bytes()).unwrap();
    m.write(0x1016, 2, &0x007F_0032u32.to_le_bytes()).unwrap();
    let beat = |m: &mut Master, node: u8| {
        m.send(
            Heartbeat {
                node: NodeId::new(node).unwrap(),
                state: NmtState::Operational,
            }
            .encode(),
        )
    };
    // Both beat: nothing.
    for _ in 0..3 {
        beat(&mut m, 0x0A);
        beat(&mut m, 0x7F);
        m.now += Duration::from_millis(40);
        m.drive.poll(m.now);
    }
    m.collect();
    assert_eq!(m.emcy_codes(), Vec::<u16>::new());
    // The master goes silent, the PLC beats on: the second entry's loss.
    beat(&mut m, 0x0A);
    m.now += Duration::from_millis(30);
    m.drive.poll(m.now);
    beat(&mut m, 0x0A);
    m.now += Duration::from_millis(30);
    m.drive.poll(m.now);
    m.collect();
    assert_eq!(m.emcy_codes(), [emcy::code::HEARTBEAT]);
}

#[test]
fn heartbeat_consumer_timeout_faults_with_8130() {
    // SYNC loss would fire first without SYNCs; this test is about the heartbeat alone.
    let mut m = Master::with(EmulatorConfig {
        sync_loss_periods: 10_000,
        ..EmulatorConfig::default()
    });
    // Watch node 0x7F (the master) with 50 ms.
    m.write(0x1016, 1, &0x007F_0032u32.to_le_bytes()).unwrap();
    m.enable();
    m.rpdo(0x0F, 300);
    m.sync();
    m.sync();
    assert_eq!(m.read(0x6077, 0).unwrap(), 300i16.to_le_bytes());
    m.send(
        Heartbeat {
            node: NodeId::new(0x7F).unwrap(),
            state: NmtState::Operational,
        }
        .encode(),
    );
    m.now += Duration::from_millis(40);
    m.drive.poll(m.now);
    assert_eq!(m.drive.state(), State::OperationEnabled);
    m.now += Duration::from_millis(20);
    m.drive.poll(m.now);
    m.collect();
    assert_eq!(m.drive.state(), State::Fault);
    assert_eq!(m.emcy_codes(), [emcy::code::HEARTBEAT]);
    assert_eq!(
        m.read(0x603F, 0).unwrap(),
        emcy::code::HEARTBEAT.to_le_bytes()
    );
    assert_eq!(m.drive.plant().torque(), 0.0);
    // Torque actual tells the truth at once, not only at the next SYNC.
    assert_eq!(m.read(0x6077, 0).unwrap(), 0i16.to_le_bytes());
}

#[test]
fn sync_loss_faults_with_8700_and_fault_reset_recovers() {
    let mut m = Master::with(EmulatorConfig {
        sync_loss_periods: 20,
        ..EmulatorConfig::default()
    });
    m.enable();
    m.rpdo(0x0F, 300);
    m.sync();
    m.now += PERIOD * 19;
    m.drive.poll(m.now);
    assert_eq!(m.drive.state(), State::OperationEnabled);
    m.now += PERIOD * 2;
    m.drive.poll(m.now);
    m.collect();
    assert_eq!(m.drive.state(), State::Fault);
    assert_eq!(m.emcy_codes(), [emcy::code::SYNC_CONTROLLER]);
    assert_eq!(m.drive.plant().torque(), 0.0);
    // Fault reset: rising edge of bit 7 (by SDO: acyclic, takes effect at once).
    m.write(0x6040, 0, &[0x00, 0]).unwrap();
    m.write(0x6040, 0, &[0x80, 0]).unwrap();
    m.collect();
    assert_eq!(m.drive.state(), State::SwitchOnDisabled);
    assert_eq!(
        m.emcy_codes(),
        [emcy::code::SYNC_CONTROLLER, emcy::code::NO_ERROR]
    );
    assert_eq!(m.read(0x603F, 0).unwrap(), [0, 0]);
}

/// Held still by the host for 600 ms (SYNC loss after 20 periods, the master's heartbeat
/// watched with 50 ms): under a master pacing by virtual time with the plant on the sync
/// clock, both watches start again at the end of the stall and judge from there; with the
/// wall clock, or under a master in real time (whose stall a drive must see), the stall is
/// a connection loss (the heartbeat's, judged first).
#[test]
fn a_drive_held_still_by_its_host_starts_its_watches_again_only_in_virtual_time() {
    for (clock, virtual_pace) in [
        (Clock::Sync, true),
        (Clock::Wall, true),
        (Clock::Sync, false),
    ] {
        let mut m = Master::with(EmulatorConfig {
            sync_loss_periods: 20,
            clock,
            ..EmulatorConfig::default()
        });
        m.drive.set_virtual_pace(virtual_pace);
        m.write(0x1016, 1, &0x007F_0032u32.to_le_bytes()).unwrap();
        m.enable();
        m.rpdo(0x0F, 300);
        m.sync();
        m.send(
            Heartbeat {
                node: NodeId::new(0x7F).unwrap(),
                state: NmtState::Operational,
            }
            .encode(),
        );
        m.now += Duration::from_millis(600);
        let restarted = m.drive.held_still(m.now);
        m.drive.poll(m.now + Duration::from_micros(1));
        m.collect();
        if (clock, virtual_pace) != (Clock::Sync, true) {
            assert!(!restarted);
            assert_eq!(m.drive.state(), State::Fault);
            assert_eq!(m.emcy_codes(), [emcy::code::HEARTBEAT]);
            continue;
        }
        assert!(restarted);
        assert_eq!(m.drive.stats().held_still, 1);
        assert_eq!(m.drive.state(), State::OperationEnabled);
        // From the end of the stall: 20 periods of SYNC, 50 ms of heartbeat.
        m.now += PERIOD * 19;
        m.drive.poll(m.now);
        assert_eq!(m.drive.state(), State::OperationEnabled);
        m.sync();
        m.now += Duration::from_millis(35);
        m.drive.poll(m.now);
        m.collect();
        assert_eq!(m.drive.state(), State::Fault);
        assert_eq!(m.emcy_codes(), [emcy::code::HEARTBEAT]);
    }
}

#[test]
fn wrong_length_rpdo_faults_with_8210_and_is_not_used() {
    let mut m = Master::new();
    m.enable();
    m.send(CanFrame::standard(0x201, &[0x0F, 0x00, 0xE8]));
    m.sync();
    assert_eq!(m.drive.state(), State::Fault);
    assert_eq!(m.emcy_codes(), [emcy::code::PDO_LENGTH]);
    assert_eq!(m.drive.stats().rpdo_bad_length, 1);
    assert_eq!(m.drive.plant().torque(), 0.0);
    // Faulted: an RPDO asking for torque does nothing.
    m.rpdo(0x0F, 500);
    m.sync();
    assert_eq!(m.drive.plant().torque(), 0.0);
}

#[test]
fn two_rpdos_in_one_cycle_are_detected() {
    let mut m = Master::new();
    m.enable();
    m.rpdo(0x0F, 100);
    m.rpdo(0x0F, 900);
    m.sync();
    assert_eq!(m.drive.stats().rpdo_overwrites, 1);
}

#[test]
fn sync_clock_runs_are_bit_for_bit_reproducible() {
    let run = |jitter_us: u64| {
        let mut m = Master::new();
        m.enable();
        m.drive.records().for_each(drop);
        let mut samples = Vec::new();
        for k in 0..400u64 {
            // Host timing differs between the runs; plant time must not.
            m.now += Duration::from_micros(jitter_us * (k % 3));
            let torque = if k < 200 { 250 } else { -180 };
            m.rpdo(0x0F, torque);
            m.sync();
            for r in m.drive.records() {
                if let Record::Sync(s) = r {
                    samples.push(s.truth);
                }
            }
        }
        samples
    };
    let a = run(0);
    let b = run(137);
    assert_eq!(a.len(), 400);
    assert!(
        a.iter().zip(&b).all(|(x, y)| x == y),
        "plant truth differs between runs"
    );
}

#[test]
fn by_default_the_drive_faults_after_three_missed_syncs_as_a_real_one() {
    let mut m = Master::new();
    m.enable();
    m.sync();
    // 3 periods without SYNC: still inside the window.
    m.now += PERIOD * 3;
    m.drive.poll(m.now);
    assert_eq!(m.drive.state(), State::OperationEnabled);
    // Just past it: EMCY 0x8700 and the fault reaction.
    m.now += Duration::from_micros(100);
    m.drive.poll(m.now);
    m.collect();
    assert_eq!(m.drive.state(), State::Fault);
    assert!(m.emcy_codes().contains(&emcy::code::SYNC_CONTROLLER));
}

#[test]
fn a_power_cycle_at_a_sync_reboots_into_pre_operational_with_torque_off() {
    let mut emu = EmulatorConfig::default();
    emu.faults.power_cycle_at_sync = 10;
    let mut m = Master::with(emu);
    m.enable();
    // Running: torque on, TPDOs every SYNC, and a changed dictionary entry.
    m.write(0x6072, 0, &1000u16.to_le_bytes()).unwrap();
    while m.drive.stats().syncs < 9 {
        m.rpdo(0x0F, 200);
        let out = m.sync();
        assert!(out.iter().any(|f| f.standard_id() == Some(0x181)));
    }
    assert!(m.drive.truth().torque_nm > 0.0);
    m.rpdo(0x0F, 200);
    let out = m.sync();
    // The 10th SYNC: a boot-up message instead of TPDOs.
    assert!(
        out.iter().all(|f| f.standard_id() != Some(0x181)),
        "{out:?}"
    );
    assert!(
        out.iter()
            .any(|f| f.standard_id() == Some(0x701) && f.data() == [0x00]),
        "{out:?}"
    );
    assert_eq!(m.drive.nmt_state(), NmtState::PreOperational);
    assert_eq!(m.drive.state(), State::SwitchOnDisabled);
    assert_eq!(m.drive.truth().torque_nm, 0.0);
    // The default dictionary again, and no process data until it is started again.
    assert_eq!(m.read(0x6072, 0).unwrap(), 3000u16.to_le_bytes());
    m.rpdo(0x0F, 200);
    assert!(m.sync().iter().all(|f| f.standard_id() != Some(0x181)));
    assert!(
        m.drive
            .records()
            .any(|r| matches!(r, Record::PowerCycled { sync: 10 }))
    );
}

#[test]
fn a_stopped_node_answers_no_sdo() {
    let mut m = Master::new();
    m.nmt(NmtCommand::Stop);
    let f = m.client.upload(0x1000, 0, m.now).unwrap();
    let out = m.send(f);
    assert!(
        out.iter().all(|f| f.standard_id() != Some(0x581)),
        "{out:?}"
    );
    m.client = SdoClient::new(NodeId::new(1).unwrap(), Duration::from_millis(100));
    m.nmt(NmtCommand::EnterPreOperational);
    assert_eq!(m.read(0x1000, 0).unwrap().len(), 4);
}

#[test]
fn a_synchronous_rpdo_after_the_sync_window_is_discarded() {
    let mut m = Master::new();
    m.enable();
    m.write(0x1007, 0, &200u32.to_le_bytes()).unwrap();
    // 150 us after the SYNC: inside the 200 us window, applied at the next SYNC.
    m.now += Duration::from_micros(150);
    m.rpdo(0x0F, 200);
    m.sync();
    assert!((m.drive.plant().torque() - 2.0).abs() < 1e-12);
    // 250 us after: discarded (CiA 301), the command before it stays.
    m.drive.records().for_each(drop);
    m.now += Duration::from_micros(250);
    m.rpdo(0x0F, -300);
    let records: Vec<Record> = m.drive.records().collect();
    m.sync();
    assert!((m.drive.plant().torque() - 2.0).abs() < 1e-12);
    assert_eq!(m.drive.stats().rpdo_outside_window, 1);
    assert_eq!(
        records,
        [Record::RpdoOutsideWindow {
            cob_id: 0x201,
            after_us: 250,
            window_us: 200
        }]
    );
    // A window of 0 is none: the same late RPDO is applied.
    m.write(0x1007, 0, &0u32.to_le_bytes()).unwrap();
    m.now += Duration::from_micros(250);
    m.rpdo(0x0F, -300);
    m.sync();
    assert!((m.drive.plant().torque() + 3.0).abs() < 1e-12);
    assert_eq!(m.drive.stats().rpdo_outside_window, 1);
    // A wrong-length one after the window is still the length fault it is.
    m.write(0x1007, 0, &200u32.to_le_bytes()).unwrap();
    m.now += Duration::from_micros(250);
    m.send(CanFrame::standard(0x201, &[0x0F, 0x00, 0x00]));
    assert_eq!(m.drive.stats().rpdo_bad_length, 1);
    assert_eq!(m.drive.stats().rpdo_outside_window, 1);
    assert!(m.emcy_codes().contains(&0x8210), "{:?}", m.emcy_codes());
}

#[test]
fn a_change_of_mode_takes_as_long_as_the_quirk_says_and_the_old_mode_holds_meanwhile() {
    let mut emu = EmulatorConfig::default();
    emu.quirks.mode_switch_ms = 50;
    let mut m = Master::with(emu);
    let before = m.read(0x6061, 0).unwrap();
    assert_ne!(before, [10]);
    let asked = m.now;
    m.write(0x6060, 0, &[10]).unwrap();
    assert_eq!(m.read(0x6060, 0).unwrap(), [10]);
    assert_eq!(m.read(0x6061, 0).unwrap(), before);
    assert_eq!(
        m.drive.next_deadline(),
        Some(asked + Duration::from_millis(50))
    );
    m.now += Duration::from_millis(49);
    m.drive.poll(m.now);
    assert_eq!(m.read(0x6061, 0).unwrap(), before);
    m.now += Duration::from_millis(1);
    m.drive.poll(m.now);
    assert_eq!(m.read(0x6061, 0).unwrap(), [10]);
    assert_eq!(m.drive.next_deadline(), None);
    // The mode in effect asked for again: nothing to switch, at once.
    m.write(0x6060, 0, &[10]).unwrap();
    assert_eq!(m.drive.next_deadline(), None);
    assert_eq!(m.read(0x6061, 0).unwrap(), [10]);

    // By default, at once.
    let mut m = Master::new();
    m.write(0x6060, 0, &[10]).unwrap();
    assert_eq!(m.read(0x6061, 0).unwrap(), [10]);
}

#[test]
fn a_controlword_takes_effect_as_late_as_the_quirk_says_each_in_turn() {
    let mut emu = EmulatorConfig::default();
    emu.quirks.state_change_ms = 30;
    let mut m = Master::with(emu);
    let state = |m: &mut Master| {
        let sw = u16::from_le_bytes(m.read(0x6041, 0).unwrap().try_into().unwrap());
        State::from_statusword(sw)
    };
    assert_eq!(state(&mut m), Some(State::SwitchOnDisabled));
    // Shutdown, then switch on 10 ms later: each shows 30 ms after it came.
    let asked = m.now;
    m.write(0x6040, 0, &0x0006u16.to_le_bytes()).unwrap();
    assert_eq!(
        m.drive.next_deadline(),
        Some(asked + Duration::from_millis(30))
    );
    m.now += Duration::from_millis(10);
    m.write(0x6040, 0, &0x0007u16.to_le_bytes()).unwrap();
    assert_eq!(state(&mut m), Some(State::SwitchOnDisabled));
    m.now = asked + Duration::from_millis(29);
    m.drive.poll(m.now);
    assert_eq!(state(&mut m), Some(State::SwitchOnDisabled));
    m.now = asked + Duration::from_millis(30);
    m.drive.poll(m.now);
    assert_eq!(state(&mut m), Some(State::ReadyToSwitchOn));
    m.now = asked + Duration::from_millis(40);
    m.drive.poll(m.now);
    assert_eq!(state(&mut m), Some(State::SwitchedOn));
    assert_eq!(m.drive.next_deadline(), None);
    // Disable voltage: switched on still, until its time.
    m.write(0x6040, 0, &0x0000u16.to_le_bytes()).unwrap();
    m.now += Duration::from_millis(29);
    m.drive.poll(m.now);
    assert_eq!(state(&mut m), Some(State::SwitchedOn));
    m.now += Duration::from_millis(1);
    m.drive.poll(m.now);
    assert_eq!(state(&mut m), Some(State::SwitchOnDisabled));

    // By default, at once.
    let mut m = Master::new();
    m.write(0x6040, 0, &0x0006u16.to_le_bytes()).unwrap();
    assert_eq!(state(&mut m), Some(State::ReadyToSwitchOn));
}

#[test]
fn a_change_of_mode_under_halt_is_taken_ignored_or_refused_as_the_quirk_says() {
    for under_halt in [UnderHalt::Taken, UnderHalt::Ignored, UnderHalt::Refused] {
        let mut emu = EmulatorConfig::default();
        emu.quirks.mode_change_under_halt = under_halt;
        let mut m = Master::with(emu);
        let before = m.read(0x6061, 0).unwrap();
        m.write(0x6040, 0, &0x0100u16.to_le_bytes()).unwrap();
        let (asked, shown) = match under_halt {
            UnderHalt::Taken => {
                m.write(0x6060, 0, &[10]).unwrap();
                ([10].to_vec(), [10].to_vec())
            }
            UnderHalt::Ignored => {
                m.write(0x6060, 0, &[10]).unwrap();
                ([10].to_vec(), before.clone())
            }
            UnderHalt::Refused => {
                assert_eq!(m.abort(0x6060, 0, &[10]), SdoAbortCode::DeviceState);
                (before.clone(), before.clone())
            }
        };
        assert_eq!(m.read(0x6060, 0).unwrap(), asked, "{under_halt:?}");
        assert_eq!(m.read(0x6061, 0).unwrap(), shown, "{under_halt:?}");
        // Halt cleared: taken.
        m.write(0x6040, 0, &[0, 0]).unwrap();
        m.write(0x6060, 0, &[10]).unwrap();
        assert_eq!(m.read(0x6061, 0).unwrap(), [10], "{under_halt:?}");
    }
}

#[test]
fn a_tpdo_cob_id_write_that_changes_bit_30_is_refused_where_the_quirk_says() {
    let mut emu = EmulatorConfig::default();
    emu.quirks.tpdo_rtr_bit_fixed = true;
    let mut m = Master::with(emu);
    let old = u32::from_le_bytes(m.read(0x1800, 1).unwrap().try_into().unwrap());
    assert_ne!(
        old & (1 << 30),
        0,
        "the built-in TPDO1 allows no RTR: 0x{old:08X}"
    );
    // Invalidated keeping bit 30: taken; with bit 30 cleared: refused.
    m.write(0x1800, 1, &(old | 1 << 31).to_le_bytes()).unwrap();
    assert_eq!(
        m.abort(0x1800, 1, &((old | 1 << 31) & !(1 << 30)).to_le_bytes()),
        SdoAbortCode::InvalidValue
    );
    m.write(0x1800, 1, &old.to_le_bytes()).unwrap();
    // By default the bit may change.
    let mut m = Master::new();
    m.write(0x1800, 1, &((old | 1 << 31) & !(1 << 30)).to_le_bytes())
        .unwrap();
}

#[test]
fn the_first_sdo_answer_after_a_boot_comes_as_late_as_the_quirk_says() {
    let mut emu = EmulatorConfig::default();
    emu.quirks.first_sdo_answer_ms = 700;
    let mut m = Master::with(emu);
    let answers = |frames: &[CanFrame]| {
        frames
            .iter()
            .filter(|f| f.standard_id() == Some(0x581))
            .count()
    };
    let request = m.client.upload(0x1000, 0, m.now).unwrap();
    let asked = m.now;
    assert_eq!(answers(&m.send(request)), 0);
    assert_eq!(
        m.drive.next_deadline(),
        Some(asked + Duration::from_millis(700))
    );
    // Asked again meanwhile (a master's retry): answered at once.
    let mut retry = SdoClient::new(NodeId::new(1).unwrap(), Duration::from_millis(100));
    let again = retry.upload(0x1000, 0, m.now).unwrap();
    assert_eq!(answers(&m.send(again)), 1);
    m.now += Duration::from_millis(699);
    m.drive.poll(m.now);
    assert_eq!(answers(&m.collect()), 0);
    m.now += Duration::from_millis(1);
    m.drive.poll(m.now);
    assert_eq!(answers(&m.collect()), 1, "the first answer, late");
    // The requests after the first are answered at once, until the next boot.
    m.client = SdoClient::new(NodeId::new(1).unwrap(), Duration::from_millis(100));
    assert_eq!(m.read(0x1000, 0).unwrap(), 0x0002_0192u32.to_le_bytes());
    m.nmt(NmtCommand::ResetCommunication);
    let request = m.client.upload(0x1000, 0, m.now).unwrap();
    assert_eq!(answers(&m.send(request)), 0, "late again after a reset");
}
