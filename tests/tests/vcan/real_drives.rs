//! Drives the daemon has never seen, on vcan0: the emulator takes each vendor fixture's
//! EDS (tests/fixtures/eds) and the daemon checks, probes and brings it up as it would the
//! real drive on can0.

use std::process::Command;

use hil_tests::{Daemon, Scratch, analyze, bin_path, emulator, stop_emulator, vcan_iface};
use serde_json::Value;

const FIXTURES: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/fixtures");
const EXP1: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/paper-exp1.toml");

fn config(drive: &str) -> String {
    format!("{FIXTURES}/configs/{drive}-exp1.toml")
}

pub(crate) fn json_of(args: &[&str]) -> (i32, Value, String) {
    let out = Command::new(bin_path("hil-daemon"))
        .args(args)
        .output()
        .expect("hil-daemon");
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    let v = serde_json::from_str(&text).unwrap_or(Value::Null);
    (
        out.status.code().unwrap_or(-1),
        v,
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// Starts the emulated drive with `start` and waits for its NMT boot-up (0x700 + `node`,
/// one byte 0), as a master waits for a drive's: from then on it answers SDOs.
pub(crate) fn booted<T>(node: u8, start: impl FnOnce() -> T) -> T {
    use can_protocol::bus::{Bus, CanFilter, SocketCanBus};
    let id = 0x700 + u16::from(node);
    let bus = SocketCanBus::open(&vcan_iface()).expect("open");
    bus.set_filters(&[CanFilter::standard(id)]).expect("filter");
    let process = start();
    let end = std::time::Instant::now() + std::time::Duration::from_secs(10);
    loop {
        let r = bus.read_frame_deadline(end).expect("read");
        let f = r
            .unwrap_or_else(|| panic!("node {node} sent no boot-up in 10 s"))
            .frame;
        if f.data() == [0] {
            return process;
        }
    }
}

/// `check` against each EDS: EPOS4 and C5-E usable with their fallbacks, iPOS not (0x6502).
fn check(drive: &str, eds: &str) -> Value {
    let (code, v, err) = json_of(&[
        "check",
        "--config",
        &config(drive),
        "--eds",
        &format!("{FIXTURES}/eds/{eds}"),
        "--json",
    ]);
    let usable = v["usable"]
        .as_bool()
        .unwrap_or_else(|| panic!("check JSON: {err}"));
    assert_eq!(
        code,
        if usable { 0 } else { 1 },
        "{drive}: exit code follows the verdict"
    );
    eprintln!(
        "{drive}: check {}; fallbacks {}; missing {}",
        if usable { "usable" } else { "NOT usable" },
        v["plan"]["fallbacks"],
        v["plan"]["missing"]
    );
    v
}

/// `probe` of the emulated drive: identity, CiA 402 state, PDO count as the EDS has them.
fn probe(node: u8, pdos: usize) -> Value {
    let iface = vcan_iface();
    let (code, v, err) = json_of(&[
        "probe",
        "--iface",
        &iface,
        "--node-id",
        &node.to_string(),
        "--listen-ms",
        "3000",
        "--json",
    ]);
    assert_eq!(code, 0, "probe: {err}");
    assert_eq!(v["node"], node);
    assert!(
        v["device_type"].as_u64().expect("device type") & 0xFFFF == 0x0192,
        "{v}"
    );
    assert_eq!(v["pdos"].as_array().expect("pdos").len(), pdos, "{v}");
    // No NMT state asserted: these drives ship with 0x1017 = 0 (no heartbeat), and the
    // boot-up may come before the probe listens.
    v
}

/// Runs the daemon against the emulated drive; the report and the analysis.
fn run_and_analyze(drive: &str, node: u8, dir: &std::path::Path) -> (Value, Value) {
    let emu_mcap = dir.join(format!("{drive}-emu.mcap"));
    let mcap = dir.join(format!("{drive}.mcap"));
    let emu = booted(node, || emulator(&config(drive), &emu_mcap, &[]));
    let p = probe(node, if drive == "c5e" { 16 } else { 8 });
    assert_eq!(p["state"], "switch on disabled", "{p}");
    assert_eq!(p["controlword"], 0, "as it booted: {p}");
    let d = Daemon::spawn(&config(drive), &mcap, &["--pace", "asap"]);
    let (status, report) = d.finish();
    // Stopped and confirmed disabled, the drive was released: it watches no heartbeat,
    // where the bring-up had it watch the daemon's (if it has 0x1016).
    let watched = report["drive"]["plan"]["writes"]
        .as_array()
        .expect("writes")
        .iter()
        .any(|w| w["index"] == 0x1016);
    assert_eq!(report["drive"]["released"], watched, "{drive}: {report}");
    let after = probe(node, if drive == "c5e" { 16 } else { 8 });
    assert_eq!(after["watches"], serde_json::json!([]), "{drive}: {after}");
    // Left in the mode the run set, with the safe stop's last controlword: quick stop
    // (0x0002), which took the drive to switch on disabled.
    assert_eq!(after["mode_display"], 10, "{drive}: {after}");
    assert_eq!(after["controlword"], 2, "{drive}: {after}");
    let emulator_said = stop_emulator(emu);
    assert!(status.success(), "{drive}: {report}");
    assert_eq!(report["stop_cause"], "duration");
    assert_eq!(report["cycles"], 40_000);
    assert_eq!(report["final_state"], "SwitchOnDisabled");
    // The emulator's sockets turned the kernel's receive stamps on before the daemon
    // opened its own: every feedback frame's time is its arrival.
    let unstamped = report["frames_stamped_on_read"].as_u64();
    assert!(
        unstamped.is_some_and(|n| n < 100),
        "{drive}: {unstamped:?} of 40 000 cycles' frames stamped on read"
    );
    // Likewise the emulator's own (its summary says how many): it opened its socket
    // before the daemon sent anything.
    let unstamped: Option<u64> = emulator_said.lines().rev().find_map(|l| {
        let (_, tail) = l.split_once("; ")?;
        tail.split_once(" frames stamped on read")?.0.parse().ok()
    });
    assert!(
        unstamped.is_some_and(|n| n < 100),
        "{drive}: the emulator's {unstamped:?} frames stamped on read: {emulator_said}"
    );
    (report, analyze(&mcap, Some(&emu_mcap)))
}

#[test]
#[ignore = "needs a vcan interface: run tests/run.sh"]
fn vendor_drives_checked_probed_and_run_like_the_default_drive() {
    let dir = Scratch::new("vcan-real-drives");
    let epos = check("epos4", "maxon-epos4-50-5.eds");
    let c5e = check("c5e", "nanotec-c5e-2-09.eds");
    let ipos = check("ipos", "technosoft-ipos-d-v1.04.eds");
    assert!(epos["usable"].as_bool().unwrap() && c5e["usable"].as_bool().unwrap());
    let has = |v: &Value, what: &str, needle: &str| {
        v["plan"][what]
            .as_array()
            .unwrap()
            .iter()
            .any(|f| f.as_str().unwrap().contains(needle))
    };
    assert!(has(&epos, "fallbacks", "no 0x1006") && has(&epos, "fallbacks", "no 0x6072"));
    assert!(has(&c5e, "fallbacks", "no 0x6076"));
    assert!(!ipos["usable"].as_bool().unwrap() && has(&ipos, "missing", "0x6502"));

    // The default drive's run of the same experiment, the reference (the in-process bus
    // gives the vcan0 run record for record: paper.rs).
    let ref_mcap = dir.join("default.mcap");
    let out = Command::new(bin_path("hil-daemon"))
        .args([
            "run",
            "--config",
            EXP1,
            "--pace",
            "asap",
            "--duration",
            "40",
            "--json",
            "--mcap",
        ])
        .arg(&ref_mcap)
        .output()
        .unwrap();
    assert!(out.status.success());
    let reference = analyze(&ref_mcap, Some(&dir.join("default-emulator.mcap")));
    let ref_amp = reference["limit_cycle"]["amplitude_rad"]
        .as_f64()
        .expect("reference hunts");
    assert_eq!(reference["limit_cycle"]["kind"], "stick-slip");

    for (drive, node) in [("epos4", 1u8), ("c5e", 3)] {
        let (report, a) = run_and_analyze(drive, node, &dir);
        let lc = &a["limit_cycle"];
        assert_eq!(lc["kind"], "stick-slip", "{drive}: {a}");
        let amp = lc["amplitude_rad"].as_f64().unwrap();
        assert!(
            (amp - ref_amp).abs() <= 0.1 * ref_amp,
            "{drive}: amplitude {amp} vs the default drive's {ref_amp}"
        );
        let plan = &report["drive"]["plan"];
        let units: Vec<String> = plan["writes"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|w| {
                let i = w["index"].as_u64().unwrap();
                i == 0x60A9 || i == 0x6072 || i == 0x60C2
            })
            .map(|w| {
                format!(
                    "0x{:04X}:{:02X} = {} ({})",
                    w["index"].as_u64().unwrap(),
                    w["sub"].as_u64().unwrap(),
                    w["value"].as_str().unwrap(),
                    w["why"].as_str().unwrap()
                )
            })
            .collect();
        eprintln!(
            "{drive}: stick-slip amplitude {:.2} mrad (default drive {:.2} mrad), period {} s; the drive's units changed: {}; fallbacks: {}",
            amp * 1e3,
            ref_amp * 1e3,
            lc["period_s"],
            units.join("; "),
            plan["fallbacks"]
        );
    }

    // iPOS: refused before anything is enabled, naming 0x6502; the drive stays disabled.
    let emu_mcap = dir.join("ipos-emu.mcap");
    let emu = booted(1, || emulator(&config("ipos"), &emu_mcap, &[]));
    probe(1, 8);
    let out = Command::new(bin_path("hil-daemon"))
        .args([
            "run",
            "--config",
            &config("ipos"),
            "--iface",
            &vcan_iface(),
            "--pace",
            "asap",
            "--json",
            "--mcap",
        ])
        .arg(dir.join("ipos.mcap"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "iPOS must be refused");
    assert!(
        err.contains("0x6502") && err.contains("cyclic synchronous torque"),
        "{err}"
    );
    let p = probe(1, 8);
    assert_eq!(p["state"], "switch on disabled", "left disabled: {p}");
    assert_eq!(p["mode_display"], 0, "no mode was set: {p}");
    stop_emulator(emu);
}

/// What real drives do differently with a master's requests (ARCHITECTURE.md, Real drives), all at once
/// in the emulated drive's process (`[emulator.quirks]`): the first SDO answer after a
/// boot 700 ms late (past the SDO timeout of 500 ms), a change of mode that takes 1.5 s,
/// halt left set by another master with a change of mode under it ignored, and TPDO
/// COB-IDs whose bit 30 must be kept. `probe` and the daemon each meet it after a boot,
/// and bring it up and run it as any other drive, saying what they met.
#[test]
#[ignore = "needs a vcan interface: run tests/run.sh"]
fn a_drive_with_the_quirks_of_real_ones_is_brought_up_and_run() {
    let dir = Scratch::new("vcan-quirky-drive");
    let cfg = hil_tests::config_with(
        &dir,
        "paper-exp1.toml",
        "[emulator.quirks]\nfirst_sdo_answer_ms = 700\nmode_switch_ms = 1500\n\
         mode_change_under_halt = \"ignored\"\ntpdo_rtr_bit_fixed = true\n\
         [emulator.values]\n\"0x6040\" = 0x0100",
    );
    let cfg = cfg.to_str().expect("utf-8");
    let emu = booted(1, || emulator(cfg, &dir.join("emu.mcap"), &[]));
    let before = probe(1, 8);
    assert_eq!(before["controlword"], 0x0100, "{before}");
    // Booted again (NMT reset communication, which keeps the controlword), so that the
    // daemon meets the late first answer too.
    booted(1, || {
        hil_tests::run_tool("cansend", &[&vcan_iface(), "000#8201"])
    });
    let d = Daemon::spawn(
        cfg,
        &dir.join("d.mcap"),
        &["--pace", "asap", "--duration", "1"],
    );
    d.wait_for("retry 1 of 1");
    d.wait_for("confirmed cyclic synchronous torque in 0x6061 after 1.");
    let (status, report) = d.finish();
    assert!(status.success(), "{report}");
    hil_tests::assert_stop(&report, "duration");
    assert_eq!(report["cycles"], 1000, "{report}");
    let plan = &report["drive"]["plan"];
    let writes = plan["writes"].as_array().expect("writes");
    let at = |index: u64| writes.iter().position(|w| w["index"] == index);
    assert!(
        at(0x6040).is_some_and(|c| at(0x6060).is_some_and(|m| c < m)),
        "halt cleared before the mode: {plan}"
    );
    assert!(
        plan["warnings"]
            .as_array()
            .expect("warnings")
            .iter()
            .any(|w| w
                .as_str()
                .is_some_and(|w| w.contains("halt (bit 8) left set"))),
        "{plan}"
    );
    let after = probe(1, 8);
    assert_eq!(after["mode_display"], 10, "{after}");
    stop_emulator(emu);
}
