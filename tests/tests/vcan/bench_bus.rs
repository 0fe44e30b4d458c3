//! The bus as it is on a bench, on vcan0 with daemon and emulator as separate processes:
//! a drive that power-cycles mid-run, another master's NMT commands and SYNCs, EMCYs
//! decoded in the log. Each asserts the cause, the final drive state and where it came
//! from, and that both MCAPs are complete.

use hil_log::{ReadBack, read_messages};
use hil_tests::{Daemon, run_tool, scratch_dir, stop_emulator, vcan_iface};

const CONFIG: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/paper-exp2.toml");

fn complete(path: &std::path::Path) -> ReadBack {
    let back = read_messages(&std::fs::read(path).expect("MCAP exists")).expect("an MCAP");
    assert!(!back.truncated, "{} is complete", path.display());
    back
}

/// The emulator and an asap daemon run of 600 s on `config`, once its loop has closed on the
/// drive's feedback.
fn enabled(dir: &std::path::Path, config: &str) -> (hil_tests::LineProcess, Daemon) {
    let emu = hil_tests::emulator(config, &dir.join("emu.mcap"), &[]);
    let d = Daemon::spawn(
        config,
        &dir.join("d.mcap"),
        &["--pace", "asap", "--duration", "600"],
    );
    // The cycle itself running, with a state of the drive to report: what the tests
    // inject must meet a run in control.
    d.wait_for("the drive is under control");
    (emu, d)
}

fn with(dir: &std::path::Path, extra: &str) -> String {
    let path = hil_tests::config_with(dir, "paper-exp2.toml", extra);
    path.to_str().expect("utf-8").to_owned()
}

#[test]
#[ignore = "needs a vcan interface: run tests/run.sh"]
fn a_drive_power_cycled_mid_run_gets_no_setpoint_and_is_read_by_sdo() {
    let dir = scratch_dir("bench-power-cycle");
    let config = with(&dir, "[emulator.faults]\npower_cycle_at_sync = 1500");
    let emu = hil_tests::emulator(&config, &dir.join("emu.mcap"), &[]);
    let d = Daemon::spawn(
        &config,
        &dir.join("d.mcap"),
        &["--pace", "asap", "--duration", "600"],
    );
    let (status, v) = d.finish();
    assert_eq!(status.code(), Some(1));
    assert_eq!(v["stop_cause"], "drive_rebooted", "{v}");
    assert_eq!(v["final_state_from"], "sdo", "{v}");
    assert_eq!(v["final_state"], "SwitchOnDisabled", "{v}");
    assert_eq!(v["stop_confirmed"], true, "{v}");
    stop_emulator(emu);
    let daemon = complete(&dir.join("d.mcap"));
    let at = |topic: &str, text: &str| -> Vec<u64> {
        daemon
            .messages
            .iter()
            .filter(|(t, _, j)| t == topic && j.contains(text))
            .map(|(_, at, _)| *at)
            .collect()
    };
    // The reboot's boot-up is the last one (one from the bring-up, a reset communication,
    // may be logged with the bring-up's traffic before it) and came mid-run.
    let boot = at("/daemon/can/rx", "\"text\":\"701#00\"");
    let rpdos = at("/daemon/can/tx", "\"text\":\"201#");
    let reboot = *boot.last().expect("the reboot's boot-up message");
    assert!(rpdos.iter().any(|t| *t < reboot), "the reboot came mid-run");
    let late = rpdos.into_iter().filter(|t| *t > reboot).count();
    assert_eq!(late, 0, "{late} RPDOs went into the rebooted drive");
    let emu_log = complete(&dir.join("emu.mcap"));
    assert!(
        emu_log
            .messages
            .iter()
            .any(|(t, _, j)| t == "/drive/event" && j.contains("PowerCycled")),
        "the injection is logged"
    );
    std::fs::remove_dir_all(&dir).expect("clean up");
}

#[test]
#[ignore = "needs a vcan interface: run tests/run.sh"]
fn nmt_commands_from_another_master_stop_the_run() {
    // Pre-operational: the drive leaves operation with torque on and faults, and answers
    // SDO; stopped: it answers nothing, so the state is its last TPDO's, and says so.
    for (frame, state, from, confirmed) in [
        ("000#8001", "Fault", "sdo", true),
        ("000#0201", "OperationEnabled", "tpdo", false),
    ] {
        let dir = scratch_dir("bench-foreign-nmt");
        let config = with(&dir, "[limits]\nsdo_timeout_ms = 200\nsdo_retries = 0");
        let (emu, d) = enabled(&dir, &config);
        run_tool("cansend", &[&vcan_iface(), frame]);
        let (status, v) = d.finish();
        assert_eq!(status.code(), Some(1), "{frame}: {v}");
        assert_eq!(v["stop_cause"], "foreign_nmt", "{frame}: {v}");
        assert_eq!(
            v["final_state"].to_string().trim_matches('"'),
            state,
            "{frame}: {v}"
        );
        assert_eq!(v["final_state_from"], from, "{frame}: {v}");
        assert_eq!(v["stop_confirmed"], confirmed, "{frame}: {v}");
        stop_emulator(emu);
        let daemon = complete(&dir.join("d.mcap"));
        assert!(
            daemon
                .messages
                .iter()
                .any(|(t, _, j)| t == "/drive/state" && j.contains("ForeignNmt")),
            "{frame}: logged"
        );
        complete(&dir.join("emu.mcap"));
        std::fs::remove_dir_all(&dir).expect("clean up");
    }
}

#[test]
#[ignore = "needs a vcan interface: run tests/run.sh"]
fn a_second_sync_producer_stops_the_run_safely() {
    let dir = scratch_dir("bench-second-sync");
    let (emu, d) = enabled(&dir, CONFIG);
    for _ in 0..3 {
        run_tool("cansend", &[&vcan_iface(), "080#"]);
    }
    let (status, v) = d.finish();
    assert_eq!(status.code(), Some(1));
    assert_eq!(v["stop_cause"], "second_sync_producer", "{v}");
    // The interface check ran: vcan0 is virtual, so its bit rate was not checked.
    assert_eq!(v["interface"]["virtual_interface"], true, "{v}");
    assert!(v["frames_stamped_on_read"].is_u64(), "{v}");
    assert!(
        v["interface"]["notes"][0]
            .as_str()
            .is_some_and(|n| n.contains("bit-rate check skipped")),
        "{v}"
    );
    assert_eq!(v["stop_confirmed"], true, "{v}");
    assert_eq!(v["final_state_from"], "tpdo", "{v}");
    stop_emulator(emu);
    complete(&dir.join("d.mcap"));
    complete(&dir.join("emu.mcap"));
    std::fs::remove_dir_all(&dir).expect("clean up");
}

#[test]
#[ignore = "needs a vcan interface: run tests/run.sh"]
fn a_second_daemon_on_the_bus_is_refused_before_it_touches_the_drive() {
    let dir = scratch_dir("bench-second-daemon");
    let (emu, d) = enabled(&dir, CONFIG);
    // The same command again, in another terminal: it hears the first one's SYNC and its
    // commands to the drive.
    let second = dir.join("second.mcap");
    let out = hil_tests::hil_daemon(&[
        "run",
        "--config",
        CONFIG,
        "--iface",
        &vcan_iface(),
        "--pace",
        "asap",
        "--duration",
        "5",
        "--mcap",
        second.to_str().expect("utf-8"),
    ]);
    let said = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{said}");
    assert!(
        said.contains("another master is running on this bus")
            && said.contains("SYNC frame(s) (COB-ID 0x080)")
            && said.contains("RPDO(s) to node 1 (COB-ID 0x201)"),
        "{said}"
    );
    // The first run never saw it: it goes on to its Ctrl-C.
    run_tool("kill", &["-INT", &d.pid().to_string()]);
    let (status, v) = d.finish();
    assert_eq!(status.code(), Some(130), "{v}");
    assert_eq!(v["stop_cause"], "sigint", "{v}");
    assert_eq!(v["stop_confirmed"], true, "{v}");
    assert_eq!(v["drive"]["released"], true, "{v}");
    stop_emulator(emu);
    complete(&dir.join("d.mcap"));
    complete(&second);
    std::fs::remove_dir_all(&dir).expect("clean up");
}

#[test]
#[ignore = "needs a vcan interface: run tests/run.sh"]
fn an_emcy_is_logged_with_its_meaning() {
    let dir = scratch_dir("bench-emcy-meaning");
    let (emu, d) = enabled(&dir, CONFIG);
    // DC link overvoltage, error register generic + voltage.
    run_tool("cansend", &[&vcan_iface(), "081#1032050000000000"]);
    let (_, v) = d.finish();
    assert_eq!(v["stop_cause"], "emcy", "{v}");
    stop_emulator(emu);
    let daemon = complete(&dir.join("d.mcap"));
    assert!(
        daemon.messages.iter().any(|(t, _, j)| t == "/log"
            && j.contains(
                "0x3210 DC link overvoltage (voltage), error register 0x05 [generic, voltage]"
            )),
        "the EMCY explained in the log"
    );
    assert!(
        daemon
            .messages
            .iter()
            .any(|(t, _, j)| t == "/drive/state"
                && j.contains("\"meaning\":\"DC link overvoltage\"")),
        "and in the drive state record"
    );
    std::fs::remove_dir_all(&dir).expect("clean up");
}

#[test]
#[ignore = "needs a vcan interface: run tests/run.sh"]
fn error_frames_on_vcan0_are_counted_by_both_and_bus_off_stops_the_run() {
    use socketcan::{CanErrorFrame, CanSocket, Socket};
    let dir = scratch_dir("bench-error-frames");
    let (emu, d) = enabled(&dir, CONFIG);
    // From a raw socket, as a controller driver would: error-passive (with counters),
    // then bus-off.
    let raw = CanSocket::open(&vcan_iface()).expect("raw socket");
    let passive = CanErrorFrame::new_error(0x204, &[0, 0x30, 0, 0, 0, 0, 130, 8]).expect("frame");
    raw.write_frame(&passive).expect("write error-passive");
    let bus_off = CanErrorFrame::new_error(0x040, &[]).expect("frame");
    raw.write_frame(&bus_off).expect("write bus-off");
    let (status, v) = d.finish();
    assert_eq!(status.code(), Some(1));
    assert_eq!(v["stop_cause"], "bus_off", "{v}");
    assert_eq!(v["can_errors"]["error_passive"], 1, "{v}");
    assert_eq!(v["can_errors"]["bus_off"], 1, "{v}");
    assert_eq!(v["error_counters_max"][0], 130, "{v}");
    // vcan0 itself never goes bus-off: the safe stop goes through.
    assert_eq!(v["stop_confirmed"], true, "{v}");
    assert!(
        ["SwitchOnDisabled", "ReadyToSwitchOn", "Fault"]
            .iter()
            .any(|s| v["final_state"] == *s),
        "{v}"
    );
    stop_emulator(emu);
    let daemon = complete(&dir.join("d.mcap"));
    assert!(
        daemon
            .messages
            .iter()
            .any(|(t, _, j)| t == "/drive/state" && j.contains("bus_off"))
    );
    let emu_log = complete(&dir.join("emu.mcap"));
    assert!(
        emu_log
            .messages
            .iter()
            .any(|(t, _, j)| t == "/drive/event" && j.contains("error_passive")),
        "the emulator counts and logs them too"
    );
    std::fs::remove_dir_all(&dir).expect("clean up");
}

/// Sets the interface up again when dropped, so a failing test still leaves a bus.
struct UpAgain;

impl Drop for UpAgain {
    fn drop(&mut self) {
        let _ = std::process::Command::new("ip")
            .args(["link", "set", &vcan_iface(), "up"])
            .status();
    }
}

#[test]
#[ignore = "needs a vcan interface: run tests/run.sh"]
fn a_down_or_missing_interface_is_refused_before_anything_with_the_fix() {
    let dir = scratch_dir("bench-iface-check");
    let iface = vcan_iface();
    let mcap = dir.join("d.mcap");
    let _up = UpAgain;
    run_tool("ip", &["link", "set", &iface, "down"]);
    let out = std::process::Command::new(hil_tests::bin_path("hil-daemon"))
        .args(["run", "--config", CONFIG, "--iface", &iface, "--mcap"])
        .arg(&mcap)
        .output()
        .expect("run");
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains(&format!(
            "`{iface}` is down: bring it up with `ip link set {iface} up`"
        )),
        "{err}"
    );
    assert!(!mcap.exists(), "no MCAP for a run that never started");
    run_tool("ip", &["link", "set", &iface, "up"]);
    let out = std::process::Command::new(hil_tests::bin_path("hil-daemon"))
        .args(["run", "--config", CONFIG, "--iface", "nosuchcan4", "--mcap"])
        .arg(&mcap)
        .output()
        .expect("run");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("`nosuchcan4` does not exist"), "{err}");
    assert!(!mcap.exists());
    std::fs::remove_dir_all(&dir).expect("clean up");
}
