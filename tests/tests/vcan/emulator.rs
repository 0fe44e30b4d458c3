//! The emulator as its own process on vcan0 answers `cansend`-injected NMT and SDO frames;
//! `candump` sees the answers.

use std::process::{Child, Command};
use std::time::{Duration, Instant};

use can_protocol::bus::SocketCanBus;
use can_protocol::text::parse_log_line;
use hil_log::read_messages;
use hil_tests::{LineProcess, Scratch, bin_path, run_tool, vcan_iface};

use super::candump;

/// Waits for candump to print a frame whose `cansend` text is `want`.
fn expect(dump: &LineProcess, want: &str) {
    let deadline = Instant::now() + Duration::from_secs(10);
    while Instant::now() < deadline {
        if let Some(line) = dump.next_line(Duration::from_millis(200)) {
            let l = parse_log_line(&line).unwrap_or_else(|e| panic!("{line}: {e}"));
            if l.frame.to_string() == want {
                return;
            }
        }
    }
    panic!("candump never showed {want}");
}

fn terminate(mut child: Child) -> std::process::ExitStatus {
    run_tool("kill", &["-TERM", &child.id().to_string()]);
    child.wait().expect("wait for the emulator")
}

#[test]
#[ignore = "needs a vcan interface: run tests/run.sh"]
fn emulator_process_answers_cansend_nmt_and_sdo() {
    let iface = vcan_iface();
    let dir = Scratch::new("emu-vcan");
    let mcap = dir.join("emulator.mcap");
    let probe_tx = SocketCanBus::open(&iface).expect("open");
    let dump = candump(&probe_tx);
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/paper-exp1.toml");
    let emu = Command::new(bin_path("plant-emulator"))
        .args([
            "--config",
            config,
            "--iface",
            &iface,
            "--node-id",
            "5",
            "--mcap",
        ])
        .arg(&mcap)
        .spawn()
        .expect("start plant-emulator");
    expect(&dump, "705#00");
    // Device type of a CiA 402 servo drive (the example, on node 5).
    run_tool("cansend", &[&iface, "605#4000100000000000"]);
    expect(&dump, "585#4300100092010200");
    // An object that does not exist: abort 0x06020000.
    run_tool("cansend", &[&iface, "605#4000200000000000"]);
    expect(&dump, "585#8000200000000206");
    // Producer heartbeat 100 ms, acknowledged, then heartbeats in pre-operational.
    run_tool("cansend", &[&iface, "605#2B17100064000000"]);
    expect(&dump, "585#6017100000000000");
    expect(&dump, "705#7F");
    // NMT start node 5: the heartbeat says operational.
    run_tool("cansend", &[&iface, "000#0105"]);
    expect(&dump, "705#05");
    // A mode the drive does not implement is refused (0x06090030).
    run_tool("cansend", &[&iface, "605#2F60600008000000"]);
    expect(&dump, "585#8060600030000906");
    // Reset communication: boot-up again.
    run_tool("cansend", &[&iface, "000#8205"]);
    expect(&dump, "705#00");
    let status = terminate(emu);
    assert!(
        status.success(),
        "SIGTERM ends the emulator cleanly: {status}"
    );
    let back = read_messages(&std::fs::read(&mcap).expect("MCAP written")).expect("readable");
    assert!(!back.truncated, "SIGTERM finishes the MCAP");
    let rx: Vec<&str> = back
        .messages
        .iter()
        .filter(|(t, _, _)| t == "/emulator/can/rx")
        .map(|(_, _, j)| j.as_str())
        .collect();
    assert!(
        rx.iter()
            .any(|j| j.contains("\"text\":\"605#4000100000000000\"")),
        "received frames are logged"
    );
    assert!(
        back.messages
            .iter()
            .any(|(t, _, j)| t == "/emulator/can/tx" && j.contains("585#4300100092010200"))
    );
}

#[test]
#[ignore = "needs a vcan interface: run tests/run.sh"]
fn emulator_refuses_a_missing_interface_and_writes_nothing() {
    let dir = Scratch::new("emu-noiface");
    let mcap = dir.join("x.mcap");
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/paper-exp1.toml");
    let out = Command::new(bin_path("plant-emulator"))
        .args(["--config", config, "--iface", "nosuchcan3", "--mcap"])
        .arg(&mcap)
        .output()
        .expect("run");
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("nosuchcan3"));
    assert!(!mcap.exists(), "no output left behind");
}

/// Another run's MCAP at `--mcap` is refused, naming it, and left as it was; with
/// `--overwrite` the emulator replaces it.
#[test]
#[ignore = "needs a vcan interface: run tests/run.sh"]
fn the_emulator_overwrites_no_log_without_being_told() {
    let dir = Scratch::new("emu-no-overwrite");
    let mcap = dir.join("taken.mcap");
    std::fs::write(&mcap, b"another run's log").expect("write");
    let config = hil_tests::repo_config("paper-exp2.toml");
    let iface = vcan_iface();
    let args = [
        "--config",
        &config,
        "--iface",
        &iface,
        "--mcap",
        mcap.to_str().expect("utf-8"),
    ];
    let out = Command::new(bin_path("plant-emulator"))
        .args(args)
        .output()
        .expect("run the emulator");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("taken.mcap") && err.contains("--overwrite"),
        "{err}"
    );
    assert_eq!(std::fs::read(&mcap).expect("read"), b"another run's log");
    use can_protocol::bus::{Bus, CanFilter};
    let watch = SocketCanBus::open(&iface).expect("open");
    watch
        .set_filters(&[CanFilter::standard(0x701)])
        .expect("filter");
    let emu = hil_tests::emulator(&config, &mcap, &["--overwrite"]);
    // Its boot-up message goes out once its log is open.
    let boot = watch
        .read_frame_deadline(Instant::now() + Duration::from_secs(10))
        .expect("read");
    assert!(boot.is_some(), "the emulator's boot-up message");
    hil_tests::stop_emulator(emu);
    let back = read_messages(&std::fs::read(&mcap).expect("read")).expect("an MCAP");
    assert!(!back.truncated);
}
