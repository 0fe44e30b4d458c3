//! A drive on a CANopen stack this project did not write: python canopen's LocalNode
//! (its SDO server, NMT slave, heartbeat producer and PDO maps) serving maxon's EPOS4 EDS,
//! with the least of a CST drive on top (tests/interop/canopen_drive.py). The daemon
//! probes it, brings it up, closes the loop on it and stops it, as it would a real drive.

use std::time::Duration;

use hil_tests::{Daemon, LineProcess, Scratch, python, vcan_iface};
use serde_json::Value;

const TESTS: &str = env!("CARGO_MANIFEST_DIR");

/// Starts the drive as node 1 on maxon's EDS and waits for its "ready" (sent after its
/// boot-up message).
fn foreign_drive() -> LineProcess {
    foreign_drive_of(&format!("{TESTS}/fixtures/eds/maxon-epos4-50-5.eds"))
}

/// [`foreign_drive`] on the EDS `eds`.
fn foreign_drive_of(eds: &str) -> LineProcess {
    let script = format!("{TESTS}/interop/canopen_drive.py");
    let eds = eds.to_owned();
    let iface = vcan_iface();
    // What the EDS leaves without a value, as in tests/fixtures/configs/epos4-exp1.toml;
    // the serial number (0x1018:04) stays without one. An EPOS4 keeps 0x6076 in uNm.
    let mut args = vec![
        script.as_str(),
        iface.as_str(),
        "1",
        eds.as_str(),
        "--rated-torque-unit",
        "uNm",
    ];
    for v in [
        "0x1000=0x00020192",
        "0x6502=0x000003A5",
        "0x6076=10000000",
        "0x1018:01=0x000000FB",
        "0x1018:02=0x61500000",
        "0x1018:03=0x01700000",
    ] {
        args.extend(["--value", v]);
    }
    let drive = LineProcess::spawn(&python(), &args);
    // python canopen parses the EDS first: seconds in the VM's software emulation.
    loop {
        match drive.next_line(Duration::from_secs(60)) {
            Some(l) if l == "ready" => return drive,
            Some(_) => {}
            None => panic!("the python canopen drive did not start within 60 s"),
        }
    }
}

fn probe() -> Value {
    let iface = vcan_iface();
    let (code, v, err) = crate::real_drives::json_of(&[
        "probe",
        "--iface",
        &iface,
        "--node-id",
        "1",
        "--listen-ms",
        "500",
        "--json",
    ]);
    assert_eq!(code, 0, "probe: {err}");
    v
}

#[test]
#[ignore = "needs a vcan interface: run tests/run.sh"]
fn a_drive_on_python_canopens_stack_is_probed_brought_up_run_and_released() {
    let dir = Scratch::new("vcan-foreign-stack");
    let mut drive = foreign_drive();

    // Objects the maker left without a value (the serial number, the device name) are
    // absent to the probe, not its end: python canopen aborts their upload with 0x060A0023.
    let before = probe();
    assert_eq!(before["device_type"], 0x0002_0192, "{before}");
    assert_eq!(before["vendor_id"], 0xFB, "{before}");
    assert_eq!(before["serial"], Value::Null, "{before}");
    assert_eq!(before["device_name"], Value::Null, "{before}");
    assert_eq!(before["state"], "switch on disabled", "{before}");

    let config = format!("{TESTS}/fixtures/configs/foreign-epos4.toml");
    let mcap = dir.join("foreign.mcap");
    let (status, report) = Daemon::spawn(&config, &mcap, &[]).finish();
    assert!(status.success(), "{report}");
    hil_tests::assert_stop(&report, "duration");
    assert_eq!(report["final_state"], "SwitchOnDisabled", "{report}");
    assert_eq!(report["drive"]["released"], true, "{report}");
    // 5 s at 100 Hz (periods the VM held the cycle past are overruns), and the loop
    // closed on the drive's rigid motor: of the 1 rad step, less than a fifth is left.
    // (Within 10 mrad on a quiet host; in the VM, where python takes some 20 ms a SYNC,
    // -0.085 rad once after 446 cycles: the response is the VM's, the count is ours.)
    let cycles = report["cycles"].as_u64().expect("cycles");
    let overruns = report["overruns"].as_u64().expect("overruns");
    assert!((495..=505).contains(&(cycles + overruns)), "{report}");
    assert!(cycles >= 250, "{report}");
    let error = report["final_error_rad"].as_f64().expect("final error");
    assert!(error.abs() < 0.2, "final error {error} rad: {report}");

    // The drive itself says how it went: one transition per controlword, enabled once,
    // stopped by quick stop, then disabled.
    let after = probe();
    assert_eq!(after["state"], "switch on disabled", "{after}");
    assert_eq!(after["heartbeat_ms"], 2000, "{after}");
    assert_eq!(after["watches"], serde_json::json!([]), "{after}");
    hil_tests::run_tool("kill", &["-TERM", &drive.pid().to_string()]);
    assert!(
        drive.wait().is_some_and(|s| s.success()),
        "the drive ends on SIGTERM"
    );
    let mut said = Vec::new();
    while let Some(l) = drive.next_line(Duration::from_secs(5)) {
        if l.starts_with("cia402 ") {
            said.push(l);
        }
    }
    assert_eq!(
        said,
        [
            "cia402 switch on disabled -> ready to switch on",
            "cia402 ready to switch on -> switched on",
            "cia402 switched on -> operation enabled",
            "cia402 operation enabled -> quick stop active",
            "cia402 quick stop active -> switch on disabled",
        ],
        "{}",
        drive.stderr()
    );
}

/// A drive on python canopen's stack that keeps 0x60C2:02 read-only (maxon's EDS with
/// `AccessType=ro` there), at -2, -3 and -4: python canopen aborts the write of it with
/// 0x06010002. The run's SYNC period is 10 ms, 1 x 10^-2 s: at -2 the drive holds the
/// exponent wanted (not written); at -3 and -4 the bring-up keeps the drive's exponent
/// and scales 0x60C2:01 to it (10, 100). Each runs, its interpolation period the SYNC
/// period.
#[test]
#[ignore = "needs a vcan interface: run tests/run.sh"]
fn a_python_canopen_drive_with_a_read_only_interpolation_exponent_is_brought_up_and_run() {
    let dir = Scratch::new("vcan-foreign-ro-60c2");
    let maxon = std::fs::read_to_string(format!("{TESTS}/fixtures/eds/maxon-epos4-50-5.eds"))
        .expect("maxon's EDS");
    let entry = "[60C2sub2]\r\nParameterName=Interpolation time index\r\nObjectType=0x7\r\nDataType=0x2\r\nAccessType=rww\r\nDefaultValue=-3";
    assert!(maxon.contains(entry), "maxon's EDS changed");
    let config = format!("{TESTS}/fixtures/configs/foreign-epos4.toml");
    for (exponent, value) in [(-2, 1), (-3, 10), (-4, 100)] {
        let ro = entry
            .replace("AccessType=rww", "AccessType=ro")
            .replace("DefaultValue=-3", &format!("DefaultValue={exponent}"));
        let eds = dir.join(format!("ro{exponent}.eds"));
        std::fs::write(&eds, maxon.replace(entry, &ro)).expect("write EDS");
        let mut drive = foreign_drive_of(eds.to_str().expect("utf-8"));
        let mcap = dir.join(format!("ro{exponent}.mcap"));
        let (status, report) = Daemon::spawn(&config, &mcap, &[]).finish();
        hil_tests::run_tool("kill", &["-TERM", &drive.pid().to_string()]);
        drive.wait();
        assert!(status.success(), "{exponent}: {report}");
        assert_eq!(report["stop_cause"], "duration", "{exponent}: {report}");
        let plan = &report["drive"]["plan"];
        let writes = plan["writes"].as_array().expect("writes");
        let sub = |s: u64| {
            writes
                .iter()
                .find(|w| w["index"] == 0x60C2 && w["sub"] == s)
        };
        assert!(sub(2).is_none(), "{exponent}: 0x60C2:02 written: {plan}");
        let written = sub(1).and_then(|w| w["value"].as_str()).expect("0x60C2:01");
        assert_eq!(written, format!("0x{value:X}"), "{exponent}: {plan}");
        let period = can_protocol::profile::interpolation_period_us(value, exponent);
        assert_eq!(period, Some(10_000), "{exponent}");
        let said = if exponent == -2 {
            "0x60C2:02 is read-only and holds -2 already: not written".to_owned()
        } else {
            format!("0x60C2:02 is read-only at {exponent}, not -2: 0x60C2:01 = {value} instead")
        };
        let all = format!("{}{}", plan["kept"], plan["fallbacks"]);
        assert!(all.contains(&said), "{exponent}: {plan}");
    }
}

/// python canopen's master (tests/interop/canopen_master.py) on the emulated drive of
/// `config`, from `eds`: its JSON report, once the emulator has ended cleanly.
fn mastered_by_python(config: &str, eds: &std::path::Path, emu_mcap: &std::path::Path) -> Value {
    let emu = crate::real_drives::booted(1, || hil_tests::emulator(config, emu_mcap, &[]));
    let out = std::process::Command::new(python())
        .arg(format!("{TESTS}/interop/canopen_master.py"))
        .args([&vcan_iface(), "1"])
        .arg(eds)
        .output()
        .expect("canopen_master.py");
    let text = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    let v: Value = serde_json::from_str(&text)
        .unwrap_or_else(|e| panic!("canopen_master.py printed no JSON ({e}): {text} {stderr}"));
    let emulator_said = hil_tests::stop_emulator(emu);
    assert!(out.status.success(), "{v}\n{stderr}\n{emulator_said}");
    assert_eq!(v["error"], Value::Null, "{v}");
    v
}

/// The other way round: python canopen as the master, with its CiA 402 profile
/// (`BaseNode402`) and its own PDO remap (`PdoMap.save()`), drives the emulated drive:
/// the built-in one from the EDS the emulator exports, and the EPOS4 from maxon's.
#[test]
#[ignore = "needs a vcan interface: run tests/run.sh"]
fn python_canopens_cia402_master_remaps_enables_and_moves_the_emulated_drive() {
    let dir = Scratch::new("vcan-foreign-master");
    let builtin = format!("{TESTS}/../configs/paper-exp1.toml");
    let exported = dir.join("drive.eds");
    let out = std::process::Command::new(hil_tests::bin_path("plant-emulator"))
        .args(["--config", &builtin, "--export-eds"])
        .arg(&exported)
        .output()
        .expect("plant-emulator --export-eds");
    assert!(out.status.success(), "{out:?}");
    let epos4 = format!("{TESTS}/fixtures/configs/epos4-exp1.toml");
    let epos4_eds = std::path::PathBuf::from(format!("{TESTS}/fixtures/eds/maxon-epos4-50-5.eds"));
    // The EPOS4's EDS gives its device name no value: an empty string, uploaded
    // segmented with size 0.
    for (config, eds, name, log) in [
        (
            &builtin,
            &exported,
            "hil-can emulated CiA 402 drive",
            "builtin.mcap",
        ),
        (&epos4, &epos4_eds, "", "epos4.mcap"),
    ] {
        let v = mastered_by_python(config, eds, &dir.join(log));
        // A segmented upload, and the heartbeat it set.
        assert_eq!(v["device_name"], name, "{config}: {v}");
        assert_eq!(v["nmt_after_bootup"], "PRE-OPERATIONAL", "{config}: {v}");
        // Its remap took, entry by entry: the drive's default TPDO1 is statusword,
        // position, torque; an EDS that made the mapping an array had python canopen write
        // the count and no entry.
        assert_eq!(
            v["tpdo1_mapping"],
            serde_json::json!([0x6041_0010u32, 0x6077_0010u32, 0x6064_0020u32]),
            "{config}: {v}"
        );
        assert_eq!(
            v["rpdo1_mapping"],
            serde_json::json!([0x6040_0010u32, 0x6071_0010u32]),
            "{config}: {v}"
        );
        assert_eq!(v["op_mode"], "CYCLIC SYNCHRONOUS TORQUE", "{config}: {v}");
        assert_eq!(
            v["states"],
            serde_json::json!([
                "SWITCH ON DISABLED",
                "OPERATION ENABLED",
                "SWITCH ON DISABLED"
            ]),
            "{config}: {v}"
        );
        // 2 N m for half a second (the period it wrote to 0x1006 or 0x60C2), past the
        // paper's 1.5 N m breakaway: the motor turned, by more than 0.5 rad (83 443 counts
        // of 2^20 a turn).
        let moved = v["position_after"].as_i64().expect("position")
            - v["position_before"].as_i64().expect("position");
        assert!(moved > 83_443, "{config}: moved {moved} counts: {v}");
        assert_eq!(v["torque_actual"], 200, "{config}: {v}");
        assert_eq!(v["emcy"], serde_json::json!([]), "{config}: {v}");
    }
}
