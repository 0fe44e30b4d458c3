//! `hil-daemon run --iface vcan0` against `plant-emulator` as a separate process.

use std::process::{Command, Stdio};

use hil_tests::{LineProcess, bin_path, run_tool, scratch_dir, vcan_iface};
use plant_emulator::mcap_log::read_messages;
use serde_json::Value;

#[test]
#[ignore = "needs a vcan interface: run tests/run.sh"]
fn daemon_and_emulator_processes_run_the_paper_loop_on_vcan() {
    let iface = vcan_iface();
    let dir = scratch_dir("daemon-vcan");
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/paper-exp2.toml");
    let emu_mcap = dir.join("emulator.mcap");
    let mut emu = LineProcess::spawn(
        bin_path("plant-emulator").to_str().expect("utf-8 path"),
        &[
            "--config",
            config,
            "--iface",
            &iface,
            "--mcap",
            emu_mcap.to_str().expect("utf-8 path"),
        ],
    );
    let mcap = dir.join("daemon.mcap");
    let out = Command::new(bin_path("hil-daemon"))
        .args([
            "run",
            "--config",
            config,
            "--iface",
            &iface,
            "--pace",
            "asap",
            "--duration",
            "2",
            "--json",
            "--mcap",
        ])
        .arg(&mcap)
        .stderr(Stdio::inherit())
        .output()
        .expect("run hil-daemon");
    let v: Value = serde_json::from_slice(&out.stdout).expect("JSON summary");
    assert!(out.status.success(), "{v}");
    assert_eq!(v["stop_cause"], "duration");
    assert_eq!(v["stop_confirmed"], true);
    assert_eq!(v["cycles"], 2000);
    assert_eq!(v["final_state"], "SwitchOnDisabled");
    assert!(
        !read_messages(&std::fs::read(&mcap).expect("daemon MCAP"))
            .expect("readable")
            .truncated
    );
    run_tool("kill", &["-TERM", &emu.pid().to_string()]);
    // stdbuf execs the emulator, so this is its exit: the MCAP is finished after it.
    assert!(
        emu.wait().is_some_and(|s| s.success()),
        "the emulator ends cleanly on SIGTERM"
    );
    let back = read_messages(&std::fs::read(&emu_mcap).expect("emulator MCAP")).expect("readable");
    let syncs = back
        .messages
        .iter()
        .filter(|(t, _, _)| t == "/plant/sync")
        .count();
    assert!(
        syncs >= 2000,
        "the emulator saw every SYNC of the run: {syncs}"
    );
    std::fs::remove_dir_all(&dir).expect("clean up");
}
