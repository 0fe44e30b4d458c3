//! The bus as it is on a bench, on vcan0 with daemon and emulator as separate processes:
//! a drive that power-cycles mid-run, another master's NMT commands and SYNCs, EMCYs
//! decoded in the log. Each asserts the cause, the final drive state and where it came
//! from, and that both MCAPs are complete.

use hil_log::{ReadBack, read_messages};
use hil_tests::{Daemon, Scratch, run_tool, stop_emulator, vcan_iface};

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
    let dir = Scratch::new("bench-power-cycle");
    let config = with(&dir, "[emulator.faults]\npower_cycle_at_sync = 1500");
    let emu = hil_tests::emulator(&config, &dir.join("emu.mcap"), &[]);
    let d = Daemon::spawn(
        &config,
        &dir.join("d.mcap"),
        &["--pace", "asap", "--duration", "600"],
    );
    let (status, v) = d.finish();
    assert_eq!(status.code(), Some(1));
    hil_tests::assert_stop(&v, "drive_rebooted");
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
        let dir = Scratch::new("bench-foreign-nmt");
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
    }
}

#[test]
#[ignore = "needs a vcan interface: run tests/run.sh"]
fn a_second_sync_producer_stops_the_run_safely() {
    let dir = Scratch::new("bench-second-sync");
    let (emu, d) = enabled(&dir, CONFIG);
    for _ in 0..3 {
        run_tool("cansend", &[&vcan_iface(), "080#"]);
    }
    let (status, v) = d.finish();
    assert_eq!(status.code(), Some(1));
    hil_tests::assert_stop(&v, "second_sync_producer");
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
}

#[test]
#[ignore = "needs a vcan interface: run tests/run.sh"]
fn a_second_daemon_on_the_bus_is_refused_before_it_touches_the_drive() {
    let dir = Scratch::new("bench-second-daemon");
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
    hil_tests::assert_stop(&v, "sigint");
    assert_eq!(v["stop_confirmed"], true, "{v}");
    assert_eq!(v["drive"]["released"], true, "{v}");
    stop_emulator(emu);
    complete(&dir.join("d.mcap"));
    complete(&second);
}

#[test]
#[ignore = "needs a vcan interface: run tests/run.sh"]
fn an_emcy_is_logged_with_its_meaning() {
    let dir = Scratch::new("bench-emcy-meaning");
    let (emu, d) = enabled(&dir, CONFIG);
    // DC link overvoltage, error register generic + voltage.
    run_tool("cansend", &[&vcan_iface(), "081#1032050000000000"]);
    let (_, v) = d.finish();
    hil_tests::assert_stop(&v, "emcy");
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
}

#[test]
#[ignore = "needs a vcan interface: run tests/run.sh"]
fn error_frames_on_vcan0_are_counted_by_both_and_bus_off_stops_the_run() {
    use socketcan::{CanErrorFrame, CanSocket, Socket};
    let dir = Scratch::new("bench-error-frames");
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
    hil_tests::assert_stop(&v, "bus_off");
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
    let dir = Scratch::new("bench-iface-check");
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
}

/// Experiment 2's config for one axis of a two-axis bench on vcan0: at `period_us` (10 ms:
/// the VM holds the deadlines beside two emulators and two daemons), holding its drive at
/// rest (the loop closed on every SYNC; at 10 ms the paper's gains are not the design),
/// with the VM's heartbeats (2 s); `cycle` and `bus` keys added to those tables.
fn axis(dir: &std::path::Path, name: &str, period_us: u32, cycle: &str, bus: &str) -> String {
    let text = std::fs::read_to_string(CONFIG).expect("config");
    assert!(text.contains("period_us = 1000\n") && text.contains("target_rad = 1.0\n"));
    let text = text
        .replace(
            "period_us = 1000\n",
            &format!("period_us = {period_us}\n{cycle}\n"),
        )
        .replace("target_rad = 1.0\n", "target_rad = 0.0\n")
        + "\n[limits]\ndrive_heartbeat_ms = 2000\nmaster_heartbeat_ms = 2000\n"
        + &format!("\n[bus]\n{bus}\n");
    let path = dir.join(name);
    std::fs::write(&path, text).expect("write config");
    path.to_str().expect("utf-8").to_owned()
}

#[test]
#[ignore = "needs a vcan interface: run tests/run.sh"]
fn two_drives_on_one_bus_each_under_its_own_daemon_one_following_the_others_sync() {
    let dir = Scratch::new("bench-two-axes");
    let first = axis(&dir, "first.toml", 10_000, "", "");
    let emu1 = hil_tests::emulator(&first, &dir.join("emu1.mcap"), &[]);
    let emu2 = hil_tests::emulator(&first, &dir.join("emu2.mcap"), &["--node-id", "2"]);
    // The second axis follows the first's SYNC, with a node-ID of its own for its
    // heartbeat; and as it should not be set up.
    let second = |name: &str, period_us: u32, bus: &str| {
        let config = axis(&dir, name, period_us, "sync_producer = false", bus);
        let mcap = dir.join(name).with_extension("mcap");
        let args = ["--node-id", "2", "--pace", "realtime", "--duration", "2"];
        (config, mcap, args)
    };
    let run_second = |name: &str, period_us: u32, bus: &str| {
        let (config, mcap, args) = second(name, period_us, bus);
        let mut all = vec!["run", "--config", &config, "--iface"];
        let iface = vcan_iface();
        all.push(&iface);
        all.extend_from_slice(&args);
        all.extend_from_slice(&["--mcap", mcap.to_str().expect("utf-8")]);
        let out = hil_tests::hil_daemon(&all);
        complete(&mcap);
        (
            out.status.code(),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    };
    const OWN_ID: &str = "master_node_id = 126";
    // Before the first axis runs there is no SYNC to follow.
    let (code, said) = run_second("early.toml", 10_000, OWN_ID);
    assert_eq!(code, Some(1), "{said}");
    assert!(said.contains("no SYNC producer to follow"), "{said}");
    let a = Daemon::spawn(
        &first,
        &dir.join("first.mcap"),
        &["--pace", "realtime", "--duration", "600"],
    );
    a.wait_for("the drive is under control");
    // The default node-ID, the first daemon's: refused for its heartbeat.
    let (code, said) = run_second("same-id.toml", 10_000, "");
    assert_eq!(code, Some(1), "{said}");
    assert!(
        said.contains("heartbeat(s) of node 127 (COB-ID 0x77F), this daemon's own node-ID")
            && said.contains("give this daemon a node-ID of its own"),
        "{said}"
    );
    // Gains for 5 ms behind a 10 ms SYNC: refused for the period.
    let (code, said) = run_second("five-ms.toml", 5_000, OWN_ID);
    assert_eq!(code, Some(1), "{said}");
    assert!(
        said.contains("not every cycle.period_us = 5000 us"),
        "{said}"
    );
    // Set up as it should be: it runs its 200 periods of the first one's SYNC.
    let (config, mcap, args) = second("follower.toml", 10_000, OWN_ID);
    let b = Daemon::spawn(&config, &mcap, &args);
    let (status, v) = b.finish();
    assert_eq!(status.code(), Some(0), "{v}");
    hil_tests::assert_stop(&v, "duration");
    assert_eq!(v["stop_confirmed"], true, "{v}");
    assert_eq!(v["drive"]["released"], true, "{v}");
    eprintln!(
        "the follower: {} cycles, {} skipped, {} without feedback; wake-up from SYNC p50 {} p99 {} us",
        v["cycles"],
        v["overruns"],
        v["missed_feedback"],
        v["timing_us"]["wake_latency"]["p50"],
        v["timing_us"]["wake_latency"]["p99"]
    );
    let (cycles, skipped) = (v["cycles"].as_u64(), v["overruns"].as_u64());
    assert_eq!(cycles.zip(skipped).map(|(c, s)| c + s), Some(200), "{v}");
    // The first one never noticed the second: it runs on to its Ctrl-C.
    run_tool("kill", &["-INT", &a.pid().to_string()]);
    let (status, v) = a.finish();
    assert_eq!(status.code(), Some(130), "{v}");
    hil_tests::assert_stop(&v, "sigint");
    assert_eq!(v["stop_confirmed"], true, "{v}");
    stop_emulator(emu1);
    stop_emulator(emu2);
    complete(&dir.join("first.mcap"));
    complete(&mcap);
    // The second drive was enabled by its daemon (controlword 0x000F in its RPDO1).
    let emu2 = complete(&dir.join("emu2.mcap"));
    assert!(
        emu2.messages
            .iter()
            .any(|(t, _, j)| t == "/emulator/can/rx" && j.contains("\"text\":\"202#0F00")),
        "the second drive enabled by its daemon"
    );
}

/// A SYNC producer that is not a daemon, every 10 ms on the kernel's timer
/// (tests/interop/sync_producer.py), once it has started. (`cangen -g 10` sleeps 10 ms
/// between frames: in the VM its SYNC came every 11.16 ms in one run, which a follower at 10 ms
/// rightly refuses.)
fn sync_producer() -> hil_tests::LineProcess {
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/interop/sync_producer.py");
    let p = hil_tests::LineProcess::spawn(&hil_tests::python(), &[script, &vcan_iface(), "0.01"]);
    let ready = p.next_line(std::time::Duration::from_secs(30));
    assert_eq!(ready.as_deref(), Some("ready"), "the SYNC producer started");
    p
}

/// A follower behind a SYNC producer that is not a daemon (a PLC's SYNC every 10 ms), when
/// a second producer joins it at the same period: the SYNC the follower follows now comes
/// twice as often, at the kernel's arrival stamps, and the run stops with its usual safe
/// stop (the SYNC goes on, so its drive takes the stop's commands).
#[test]
#[ignore = "needs a vcan interface: run tests/run.sh"]
fn a_follower_stops_when_a_second_sync_producer_joins_the_one_it_follows() {
    let dir = Scratch::new("bench-followed-joined");
    let config = axis(&dir, "follower.toml", 10_000, "sync_producer = false", "");
    let emu = hil_tests::emulator(&config, &dir.join("emu.mcap"), &[]);
    let plc = sync_producer();
    let mcap = dir.join("d.mcap");
    let d = Daemon::spawn(&config, &mcap, &["--pace", "realtime", "--duration", "600"]);
    d.wait_for("following the SYNC of another producer");
    d.wait_for("the drive is under control");
    let second = sync_producer();
    d.wait_for("the SYNC followed now comes every");
    let (status, v) = d.finish();
    drop(second);
    drop(plc);
    assert_eq!(status.code(), Some(1), "{v}");
    hil_tests::assert_stop(&v, "sync_period");
    assert_eq!(v["stop_confirmed"], true, "{v}");
    assert_eq!(v["drive"]["released"], true, "{v}");
    eprintln!(
        "the follower: {} cycles, {} skipped before the second producer stopped it",
        v["cycles"], v["overruns"]
    );
    stop_emulator(emu);
    complete(&mcap);
    complete(&dir.join("emu.mcap"));
}
