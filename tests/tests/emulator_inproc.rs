//! The emulator as an in-process endpoint, driven over the in-process bus by a scripted
//! master: the same frames in give the same MCAP plant truth out.
#![allow(clippy::unwrap_used)] // test code: a panic is the failure report

use std::path::Path;
use std::time::{Duration, Instant};

use can_protocol::bus::{Bus, CanFilter, InProcBus};
use can_protocol::nmt::{NmtCommand, NmtMessage};
use can_protocol::sdo::SdoClient;
use can_protocol::{CanFrame, NodeId};
use hil_log::{McapLog, read_messages};
use hil_tests::Scratch;
use plant_emulator::EmulatorFile;
use plant_emulator::record::{self, EmulatorRecord};
use plant_emulator::runner::InProcEmulator;

fn wait_for(bus: &dyn Bus, id: u16) -> CanFrame {
    let deadline = Instant::now() + Duration::from_secs(5);
    loop {
        let r = bus
            .read_frame_deadline(deadline)
            .unwrap()
            .unwrap_or_else(|| panic!("no frame 0x{id:03X}"));
        if r.frame.standard_id() == Some(id) {
            return r.frame;
        }
    }
}

fn sdo_write(bus: &dyn Bus, client: &mut SdoClient, index: u16, sub: u8, data: &[u8]) {
    let f = client.download(index, sub, data, Instant::now()).unwrap();
    bus.write_frame(&f).unwrap();
    let resp = wait_for(bus, 0x581);
    let step = client.on_frame(&resp, Instant::now()).unwrap();
    assert_eq!(step.done, Some(Ok(Vec::new())), "write 0x{index:04X}");
}

/// Boots the emulator, enables it in CST and runs `cycles` SYNC/RPDO cycles with a
/// torque profile, each cycle waiting for the drive's TPDOs before the next SYNC.
fn run(mcap: &Path, cycles: u32) {
    let file = EmulatorFile::parse(
        &std::fs::read_to_string(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../configs/paper-exp2.toml"
        ))
        .unwrap(),
    )
    .unwrap();
    let bus = InProcBus::new("inproc");
    let master = bus.endpoint();
    master
        .set_filters(&[
            CanFilter::standard(0x581),
            CanFilter::standard(0x181),
            CanFilter::standard(0x281),
            CanFilter::standard(0x701),
        ])
        .unwrap();
    let log = McapLog::<EmulatorRecord>::create(mcap, record::channels(), 1 << 16).unwrap();
    let emu = InProcEmulator::spawn(&bus, &file, Some(log.sender())).unwrap();
    assert_eq!(wait_for(&master, 0x701).data(), [0x00], "boot-up");
    let mut client = SdoClient::new(NodeId::new(1).unwrap(), Duration::from_secs(1));
    sdo_write(&master, &mut client, 0x6060, 0, &[10]);
    master
        .write_frame(
            &NmtMessage {
                command: NmtCommand::Start,
                target: None,
            }
            .encode(),
        )
        .unwrap();
    for k in 0..cycles {
        let cw: u16 = match k {
            0 => 0x06,
            1 => 0x07,
            _ => 0x0F,
        };
        let torque: i16 = if k < cycles / 2 { 250 } else { -180 };
        let [c0, c1] = cw.to_le_bytes();
        let [t0, t1] = torque.to_le_bytes();
        master
            .write_frame(&CanFrame::standard(0x201, &[c0, c1, t0, t1]))
            .unwrap();
        master.write_frame(&CanFrame::standard(0x080, &[])).unwrap();
        wait_for(&master, 0x181);
        wait_for(&master, 0x281);
    }
    let stats = emu.stop().unwrap();
    assert_eq!(stats.syncs, u64::from(cycles));
    log.finish().unwrap();
}

#[test]
fn same_frames_in_give_the_same_mcap_plant_truth_out() {
    let dir = Scratch::new("emu-repro");
    let (a, b) = (dir.join("a.mcap"), dir.join("b.mcap"));
    run(&a, 300);
    run(&b, 300);
    let truth = |p: &Path| -> Vec<String> {
        let back = read_messages(&std::fs::read(p).unwrap()).unwrap();
        assert!(!back.truncated);
        back.messages
            .into_iter()
            .filter(|(t, _, _)| t == "/plant/sync" || t == "/plant/event")
            .map(|(_, _, j)| j)
            .collect()
    };
    let (ta, tb) = (truth(&a), truth(&b));
    assert!(
        ta.iter().filter(|j| j.contains("\"sync\"")).count() == 300,
        "one truth record per SYNC"
    );
    assert!(
        ta.iter().any(|j| j.contains("Breakaway")),
        "events are logged"
    );
    assert_eq!(ta, tb);
}
