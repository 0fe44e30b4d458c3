//! Faults on the live bus, with daemon and emulator as separate processes on vcan0: each
//! ends in the daemon's safe stop (or the drive's own fault reaction) with the right
//! cause, and every MCAP stays readable.

use std::time::{Duration, Instant};

use hil_log::read_messages;
use hil_tests::{Daemon, LineProcess, Scratch, run_tool, stop_emulator, vcan_iface};
use serde_json::Value;

const CONFIG: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/paper-exp2.toml");

fn readable(path: &std::path::Path) -> hil_log::ReadBack {
    read_messages(&std::fs::read(path).expect("MCAP exists")).expect("an MCAP, readable")
}

/// The drive's first fault in its MCAP: (error code, log time \[ns\]).
fn first_fault(log: &hil_log::ReadBack) -> (u64, u64) {
    let (_, at, json) = log
        .messages
        .iter()
        .find(|(t, _, j)| t == "/drive/event" && j.contains("\"Fault\""))
        .expect("the drive faulted");
    let v: Value = serde_json::from_str(json).expect("JSON");
    (v["Fault"]["code"].as_u64().expect("code"), *at)
}

fn disabled(state: &Value) -> bool {
    ["SwitchOnDisabled", "ReadyToSwitchOn", "Fault"]
        .iter()
        .any(|s| state == s)
}

#[test]
#[ignore = "needs a vcan interface: run tests/run.sh"]
fn emulator_killed_mid_run_ends_in_the_safe_stop() {
    let dir = Scratch::new("fault-kill-emu");
    let (mut emu, d) = enabled_run(&dir, "600");
    // The kill waits for the drive's first TPDO1 in the cycle (its TPDOs answer SYNC, and
    // only the cycle sends SYNC): before it, the daemon has no state of the drive to report.
    let watch = watch(&[0x181]);
    next_frame(&watch, 0x181, "the drive's TPDO1");
    run_tool("kill", &["-KILL", &emu.pid().to_string()]);
    let _ = emu.wait();
    let (status, v) = d.finish();
    assert_eq!(status.code(), Some(1));
    let cause = v["stop_cause"].as_str().expect("cause");
    assert!(cause == "no_feedback" || cause == "heartbeat_lost", "{v}");
    assert_eq!(
        v["stop_confirmed"], false,
        "a dead drive cannot confirm: {v}"
    );
    // The last state the drive reported, before it died: nothing later is invented.
    assert_eq!(v["final_state"], "OperationEnabled", "{v}");
    assert!(
        !readable(&dir.join("d.mcap")).truncated,
        "the daemon finished its MCAP"
    );
    // The emulator's MCAP was cut by SIGKILL: readable up to its last flushed chunk.
    let emu_log = readable(&dir.join("emu.mcap"));
    assert!(emu_log.truncated);
}

#[test]
#[ignore = "needs a vcan interface: run tests/run.sh"]
fn daemon_killed_mid_run_the_drive_zeroes_its_torque_itself() {
    use can_protocol::bus::Bus;
    use can_protocol::emcy::Emcy;
    let dir = Scratch::new("fault-kill-daemon");
    let (emu, mut d) = enabled_run(&dir, "600");
    // Open before the kill: the drive's EMCY comes after it. The kill waits for the
    // cycle's first SYNC ("drive enabled" is said just before the cycle thread starts).
    let watch = watch(&[0x080, 0x081]);
    next_frame(&watch, 0x080, "the cycle's SYNC");
    run_tool("kill", &["-KILL", &d.pid().to_string()]);
    d.wait();
    // The drive's own reaction, seen on the bus: SYNC loss (0x8700) or the master's
    // heartbeat lost (0x8130).
    let emcy = loop {
        let r = watch
            .read_frame_deadline(Instant::now() + Duration::from_secs(10))
            .expect("read")
            .expect("an EMCY from the drive");
        if let Ok(e) = Emcy::decode(&r.frame) {
            break e;
        }
    };
    assert!(
        emcy.error_code == 0x8700 || emcy.error_code == 0x8130,
        "EMCY 0x{:04X}",
        emcy.error_code
    );
    stop_emulator(emu);
    let log = readable(&dir.join("emu.mcap"));
    assert!(!log.truncated);
    let (code, fault_at) = first_fault(&log);
    assert_eq!(code, u64::from(emcy.error_code));
    // In fault the torque is zero: the drive's state machine went to Fault (13, 14).
    assert!(
        log.messages
            .iter()
            .any(|(t, _, j)| t == "/drive/event" && j.contains("\"number\":14")),
        "transition 14 to fault"
    );
    // Shown from its MCAP: the reaction came within the watchdog windows (SYNC loss 500
    // periods = 500 ms, heartbeat 3 x 100 ms), plus the loop's 20 ms poll and VM slack.
    let last_sync = log
        .messages
        .iter()
        .filter(|(t, _, j)| t == "/emulator/can/rx" && j.contains("\"text\":\"080#\""))
        .map(|m| m.1)
        .max()
        .expect("SYNCs");
    let reaction_ms = fault_at.saturating_sub(last_sync) as f64 / 1e6;
    eprintln!("fault reaction {reaction_ms:.1} ms after the last SYNC");
    assert!(
        reaction_ms <= 1000.0,
        "fault reaction {reaction_ms} ms after the last SYNC"
    );
}

#[test]
#[ignore = "needs a vcan interface: run tests/run.sh"]
fn an_emcy_from_cansend_ends_in_the_safe_stop() {
    let dir = Scratch::new("fault-cansend-emcy");
    let (emu, d) = enabled_run(&dir, "600");
    // Node 1, error code 0x2310 (current), error register 0x03.
    run_tool("cansend", &[&vcan_iface(), "081#1023030000000000"]);
    let (status, v) = d.finish();
    assert_eq!(status.code(), Some(1));
    hil_tests::assert_stop(&v, "emcy");
    assert_eq!(v["stop_confirmed"], true, "{v}");
    assert!(disabled(&v["final_state"]), "{v}");
    stop_emulator(emu);
    assert!(!readable(&dir.join("d.mcap")).truncated);
    assert!(!readable(&dir.join("emu.mcap")).truncated);
}

#[test]
#[ignore = "needs a vcan interface: run tests/run.sh"]
fn wrong_length_feedback_look_alikes_are_rejected_and_counted() {
    let dir = Scratch::new("fault-wrong-length");
    let (emu, d) = enabled_run(&dir, "600");
    // On the drive's TPDO ids, with the wrong lengths: the daemon must not use them.
    for f in ["181#0102", "281#01", "181#01020304050607"] {
        run_tool("cansend", &[&vcan_iface(), f]);
        d.wait_for(&format!("rejected feedback frame {}", f.to_uppercase()));
    }
    run_tool("kill", &["-INT", &d.pid().to_string()]);
    let (status, v) = d.finish();
    assert_eq!(status.code(), Some(130), "{v}");
    assert_eq!(v["stop_cause"], "sigint");
    assert_eq!(v["stop_confirmed"], true, "the run went on normally: {v}");
    assert_eq!(v["rejected_frames"], 3, "{v}");
    assert!(disabled(&v["final_state"]), "{v}");
    stop_emulator(emu);
}

#[test]
#[ignore = "needs a vcan interface: run tests/run.sh"]
fn a_cangen_flood_crashes_neither_process() {
    let dir = Scratch::new("fault-cangen");
    let (emu, d) = enabled_run(&dir, "5");
    // 2000 random frames: random ids, lengths and data, as fast as cangen sends them.
    run_tool(
        "cangen",
        &[
            &vcan_iface(),
            "-g",
            "0",
            "-n",
            "2000",
            "-I",
            "r",
            "-L",
            "r",
            "-D",
            "r",
        ],
    );
    let (status, v) = d.finish();
    // The flood may well hit the drive's own ids (NMT, RPDO, SDO) and so stop the run; it
    // must end in a summary, not a crash.
    assert!(
        status.code().is_some(),
        "the daemon was not killed by a signal"
    );
    assert!(v["stop_cause"].is_string(), "{v}");
    // The emulator survived and ends cleanly.
    stop_emulator(emu);
    assert!(!readable(&dir.join("d.mcap")).truncated);
    assert!(!readable(&dir.join("emu.mcap")).truncated);
}

/// `paper-exp2.toml` with an `[emulator.faults]` section appended, in `dir`.
fn config_with_faults(dir: &std::path::Path, faults: &str) -> String {
    let text =
        std::fs::read_to_string(CONFIG).expect("config") + "\n[emulator.faults]\n" + faults + "\n";
    let path = dir.join("faults.toml");
    std::fs::write(&path, text).expect("write config");
    path.to_str().expect("utf-8").to_owned()
}

#[test]
#[ignore = "needs a vcan interface: run tests/run.sh"]
fn dropped_tpdo_bursts_below_and_above_the_miss_limit() {
    for (len, cause) in [(3, "duration"), (8, "no_feedback")] {
        let dir = Scratch::new("fault-drop-burst");
        let config = config_with_faults(
            &dir,
            &format!("drop_burst_start = 300\ndrop_burst_len = {len}"),
        );
        let emu = hil_tests::emulator(&config, &dir.join("emu.mcap"), &[]);
        let d = Daemon::spawn(
            CONFIG,
            &dir.join("d.mcap"),
            &["--pace", "asap", "--duration", "1"],
        );
        let (status, v) = d.finish();
        assert_eq!(v["stop_cause"], cause, "burst of {len}: {v}");
        assert!(
            v["missed_feedback"].as_u64().expect("count") >= len.min(5),
            "burst of {len}: {v}"
        );
        if cause == "duration" {
            assert!(status.success(), "{v}");
        } else {
            assert_eq!(status.code(), Some(1));
        }
        assert_eq!(
            v["stop_confirmed"], true,
            "the drive answers (again) for the safe stop: {v}"
        );
        assert!(disabled(&v["final_state"]), "{v}");
        stop_emulator(emu);
        let log = readable(&dir.join("emu.mcap"));
        assert!(
            log.messages
                .iter()
                .any(|(t, _, j)| t == "/drive/event" && j.contains("Injected")),
            "the drops are logged"
        );
    }
}

#[test]
#[ignore = "needs a vcan interface: run tests/run.sh"]
fn a_second_nodes_sdo_write_is_logged_and_its_rpdo_stops_the_run() {
    let dir = Scratch::new("fault-second-sender");
    let (emu, d) = enabled_run(&dir, "600");
    // Another node writes an object the run does not set (0x2000:01, which the drive does
    // not have): warned of and logged, and the run goes on.
    run_tool("cansend", &[&vcan_iface(), "601#2300200101000000"]);
    d.wait_for("another master writes 0x2000:01 of node 1 by SDO mid-run");
    // Then RPDO1 of node 1 (controlword 0x000F, torque +100 permille): the run stops.
    run_tool("cansend", &[&vcan_iface(), "201#0F006400"]);
    d.wait_for("this run's RPDO to node 1, from another master mid-run");
    let (status, v) = d.finish();
    assert_eq!(status.code(), Some(1), "{v}");
    hil_tests::assert_stop(&v, "foreign_setpoint");
    assert_eq!(v["stop_confirmed"], true, "{v}");
    assert!(disabled(&v["final_state"]), "{v}");
    stop_emulator(emu);
    let daemon = readable(&dir.join("d.mcap"));
    assert!(
        daemon
            .messages
            .iter()
            .any(|(t, _, j)| t == "/drive/state" && j.contains("ForeignRpdo")),
        "the daemon logs it"
    );
    assert!(
        daemon.messages.iter().any(|(t, _, j)| t == "/drive/state"
            && j.contains("ForeignSdoWrite")
            && j.contains("\"index\":8192")),
        "and the SDO write before it"
    );
    let log = readable(&dir.join("emu.mcap"));
    assert!(
        log.messages
            .iter()
            .any(|(t, _, j)| t == "/drive/event" && j.contains("RpdoOverwrite")),
        "two RPDOs in one cycle (the other node's and the daemon's) are detected and logged by the drive"
    );
}

fn emulator(mcap: &std::path::Path) -> LineProcess {
    hil_tests::emulator(CONFIG, mcap, &[])
}

/// The emulator (`DIR/emu.mcap`) and an asap daemon run of `duration` s (`DIR/d.mcap`),
/// once the daemon has the drive enabled in CST.
/// A socket on the suite's interface that hears only the standard ids `ids`.
fn watch(ids: &[u16]) -> can_protocol::bus::SocketCanBus {
    use can_protocol::bus::{Bus, CanFilter, SocketCanBus};
    let bus = SocketCanBus::open(&vcan_iface()).expect("open");
    let filters: Vec<_> = ids.iter().map(|&id| CanFilter::standard(id)).collect();
    bus.set_filters(&filters).expect("filter");
    bus
}

/// Reads `bus` until a frame with the standard id `id` (10 s at most, else a panic
/// naming `what`).
fn next_frame(bus: &dyn can_protocol::bus::Bus, id: u16, what: &str) -> can_protocol::CanFrame {
    let end = Instant::now() + Duration::from_secs(10);
    loop {
        let r = bus.read_frame_deadline(end).expect("read").expect(what);
        if r.frame.standard_id() == Some(id) {
            return r.frame;
        }
    }
}

/// The emulator and a daemon run whose cycle has closed the loop: what a test does to the
/// bus from here happens mid-run. (Enabled is not enough: frames that reach the cycle
/// before its first period are the bring-up's history, logged and not acted on, and a
/// frame injected then was once never rejected.)
fn enabled_run(dir: &std::path::Path, duration: &str) -> (LineProcess, Daemon) {
    let emu = emulator(&dir.join("emu.mcap"));
    let d = Daemon::spawn(
        CONFIG,
        &dir.join("d.mcap"),
        &["--pace", "asap", "--duration", duration],
    );
    d.wait_for("drive enabled in CST");
    d.wait_for("the drive is under control");
    (emu, d)
}

/// Sets the suite's interface up again when dropped: a failing test still leaves a bus.
struct LinkUpOnDrop;

impl Drop for LinkUpOnDrop {
    fn drop(&mut self) {
        let _ = std::process::Command::new("ip")
            .args(["link", "set", &vcan_iface(), "up"])
            .status();
    }
}

/// One expedited SDO upload of `index:00` from node 1 over `bus`: the value's bytes.
fn sdo_upload(bus: &dyn can_protocol::bus::Bus, index: u16) -> Vec<u8> {
    let [lo, hi] = index.to_le_bytes();
    let request = can_protocol::CanFrame::standard(0x601, &[0x40, lo, hi, 0, 0, 0, 0, 0]);
    bus.write_frame(&request).expect("write SDO request");
    let end = Instant::now() + Duration::from_secs(5);
    loop {
        let r = bus
            .read_frame_deadline(end)
            .expect("read")
            .expect("an SDO response from the drive");
        let d = r.frame.data();
        if r.frame.standard_id() == Some(0x581) && d[1..3] == [lo, hi] {
            assert_eq!(d[0] & 0xF3, 0x43, "expedited upload response: {}", r.frame);
            let len = 4 - usize::from((d[0] >> 2) & 3);
            return d[4..4 + len].to_vec();
        }
    }
}

#[test]
#[ignore = "needs a vcan interface: run tests/run.sh"]
fn interface_down_mid_run_the_daemon_stops_and_the_drive_faults() {
    let dir = Scratch::new("fault-link-down");
    let (emu, d) = enabled_run(&dir, "600");
    let up = LinkUpOnDrop;
    run_tool("ip", &["link", "set", &vcan_iface(), "down"]);
    // The daemon sees the bus fail, retries its safe stop for the stop timeout (1 s) on a
    // bus that is down, and reports it unconfirmed.
    let (status, v) = d.finish();
    assert_eq!(status.code(), Some(1), "{v}");
    hil_tests::assert_stop(&v, "bus_error");
    assert_eq!(v["stop_confirmed"], false, "{v}");
    assert!(!readable(&dir.join("d.mcap")).truncated);
    // By now (over 1 s without SYNC or heartbeat) the drive has faulted on its own; its
    // EMCY was lost with the bus. Back up, the drive is still there and tells its state.
    drop(up);
    let probe = watch(&[0x581]);
    let statusword = u16::from_le_bytes(sdo_upload(&probe, 0x6041)[..2].try_into().expect("u16"));
    assert_eq!(
        statusword & 0x004F,
        0x0008,
        "Fault: statusword 0x{statusword:04X}"
    );
    let torque = i16::from_le_bytes(sdo_upload(&probe, 0x6077)[..2].try_into().expect("i16"));
    assert_eq!(torque, 0, "torque actual in fault");
    stop_emulator(emu);
    let log = readable(&dir.join("emu.mcap"));
    assert!(!log.truncated);
    let (code, _) = first_fault(&log);
    assert!(
        code == 0x8700 || code == 0x8130,
        "SYNC or heartbeat loss: 0x{code:04X}"
    );
}

/// Unmounts the test's tmpfs when dropped, whatever the test's outcome.
struct Unmount(std::path::PathBuf);

impl Drop for Unmount {
    fn drop(&mut self) {
        let _ = std::process::Command::new("umount").arg(&self.0).status();
    }
}

/// A full disk, for real: the daemon's logs on a 3 MB tmpfs against the emulator on
/// vcan0. The write error (ENOSPC) stops the run with `log_failed` through the safe stop
/// (confirmed), the report is printed with the error, and the log reads back up to where
/// the disk ran out.
#[test]
#[ignore = "needs a vcan interface: run tests/run.sh"]
fn a_full_disk_stops_the_run_with_log_failed() {
    let dir = Scratch::new("fault-full-disk");
    let small = dir.join("small");
    std::fs::create_dir_all(&small).expect("mkdir");
    let mounted = std::process::Command::new("mount")
        .args(["-t", "tmpfs", "-o", "size=3m", "tmpfs"])
        .arg(&small)
        .status()
        .expect("mount");
    assert!(
        mounted.success(),
        "mounting a tmpfs needs root (tests/run.sh runs the suite as root in its VM)"
    );
    let _unmount = Unmount(small.clone());
    let emu = emulator(&dir.join("emu.mcap"));
    let d = Daemon::spawn(
        CONFIG,
        &small.join("d.mcap"),
        &["--pace", "asap", "--duration", "600"],
    );
    let (status, v) = d.finish();
    assert_eq!(status.code(), Some(1), "{v}");
    hil_tests::assert_stop(&v, "log_failed");
    assert_eq!(v["stop_confirmed"], true, "{v}");
    let e = v["log_error"].as_str().expect("the error in the report");
    assert!(
        e.contains("d.mcap") && e.contains("No space left on device"),
        "{e}"
    );
    let back = readable(&small.join("d.mcap"));
    assert!(back.truncated && !back.messages.is_empty());
    stop_emulator(emu);
    assert!(!readable(&dir.join("emu.mcap")).truncated);
    drop(_unmount);
}
