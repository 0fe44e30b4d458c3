//! Drives as their makers ship them: files that bend CiA 306, objects in the maker's
//! unit, objects the drive keeps read-only. Each checked offline (`check`) and in a run
//! against the embedded emulated drive loaded with the same file.
#![allow(clippy::unwrap_used)] // test code: a panic is the failure report

use std::path::{Path, PathBuf};

use hil_tests::{Scratch, daemon_run, dcf_of, fixture_eds, hil_daemon, json_ok};
use serde_json::Value;

/// maxon's EPOS4 EDS as a commissioned drive holds it (its device type and modes, which
/// the file leaves without a value), with the `values` given besides: a DCF.
fn commissioned_epos4(values: &[(&str, &str)]) -> String {
    let mut all = vec![("1000", "0x00020192"), ("6502", "0x000003A5")];
    all.extend_from_slice(values);
    dcf_of(&fixture_eds("maxon-epos4-50-5.eds"), &all)
}

/// `text` written to `dir/name`.
fn file(dir: &Path, name: &str, text: &str) -> PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, text).unwrap();
    path
}

/// An EPOS4 50/15 as maxon's tool saves it: the motor data of the DCF (nominal
/// current 4 760 mA, torque constant `torque_constant` uNm/A, 0x6076 = 512 871 uNm: 0.513
/// Nm).
fn epos4_50_15(dir: &Path, torque_constant: &str) -> PathBuf {
    let dcf = commissioned_epos4(&[
        ("6076", "512871"),
        ("3001sub1", "4760"),
        ("3001sub5", torque_constant),
        ("1018sub3", "0x01700000"),
    ]);
    file(dir, "epos4-50-15.dcf", &dcf)
}

/// A lockstep run of the paper's experiment 1 against the emulated drive of `dcf`.
fn config(dir: &Path, dcf: &Path, drive: &str) -> PathBuf {
    let path = dir.join("drive.toml");
    std::fs::write(
        &path,
        format!(
            "[drive]\nnode_id = 1\n{drive}\n\
             [cycle]\nperiod_us = 1000\npace = \"lockstep\"\n\
             [controller]\ndesign = \"BM-high\"\n\
             [run]\nduration_s = 2.0\n\
             [emulator]\neds = \"{}\"\nsync_loss_periods = 500\n",
            dcf.display()
        ),
    )
    .unwrap();
    path
}

/// `hil-daemon check --config CONFIG --eds EDS FLAGS...`.
fn check(config: &Path, eds: &Path, flags: &[&str]) -> std::process::Output {
    let mut args: Vec<&std::ffi::OsStr> = vec!["check".as_ref(), "--config".as_ref()];
    args.extend([config.as_os_str(), "--eds".as_ref(), eds.as_os_str()]);
    args.extend(flags.iter().map(std::ffi::OsStr::new));
    hil_daemon(&args)
}

fn text(out: &std::process::Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}

/// `topic`'s messages in `mcap`, parsed.
fn messages(mcap: &Path, topic: &str) -> Vec<Value> {
    hil_log::read_log(mcap)
        .unwrap()
        .messages
        .into_iter()
        .filter(|(t, _, _)| t == topic)
        .map(|(_, _, json)| serde_json::from_str(&json).unwrap())
        .collect()
}

#[test]
fn a_drive_giving_its_rated_torque_in_micro_newton_metres_is_scaled_in_them() {
    let dir = Scratch::new("maker-units");
    let dcf = epos4_50_15(&dir, "107746");
    let cfg = config(
        &dir,
        &dcf,
        "velocity_unit = \"rpm\"\nmax_torque_permille = 3000",
    );
    let out = check(&cfg, &dcf, &[]);
    let said = text(&out);
    assert!(out.status.success(), "{said}");
    assert!(
        said.contains(
            "torque 0.0005129 Nm per per mille (0x6076 = 512871 uNm, maxon's unit), limit 3000 per mille = 1.539 Nm"
        ),
        "{said}"
    );

    let mcap = dir.join("run.mcap");
    let report = json_ok(&daemon_run(&cfg, &mcap, &[]));
    hil_tests::assert_stop(&report, "duration");
    // The torque the emulated motor receives is the torque the controller commanded, to
    // within half a per mille of 0.513 Nm (the command's quantisation).
    let commands: Vec<f64> = messages(&mcap, "/control/cycle")
        .iter()
        .map(|m| m["control"]["command_nm"].as_f64().unwrap())
        .collect();
    let applied: Vec<f64> = messages(&dir.join("run-emulator.mcap"), "/plant/sync")
        .iter()
        .map(|m| m["truth"]["torque_nm"].as_f64().unwrap())
        .collect();
    assert!(commands.len() > 1500, "{} cycles", commands.len());
    let largest = commands.iter().fold(0.0f64, |a, c| a.max(c.abs()));
    assert!(
        largest > 1.0,
        "the step asks for torque: largest {largest} Nm"
    );
    let step_nm = 0.512_871 / 1000.0;
    // The SYNC that applies a cycle's command comes a fixed number of SYNCs later; the
    // last cycle's is overridden by the safe stop's zero.
    let worst = |lag: usize| {
        commands[..commands.len() - 1]
            .iter()
            .zip(applied.iter().skip(lag))
            .map(|(c, a)| (c - a).abs())
            .fold(0.0f64, f64::max)
    };
    let (lag, err) = (0..4)
        .map(|lag| (lag, worst(lag)))
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .unwrap();
    assert!(
        err <= step_nm / 2.0 + 1e-9,
        "commanded and applied torque differ by {err} Nm at best (lag {lag}); one per mille is {step_nm} Nm"
    );
}

#[test]
fn a_rated_torque_that_disagrees_with_the_motor_data_is_refused_with_both() {
    let dir = Scratch::new("maker-units-disagree");
    let dcf = epos4_50_15(&dir, "50000");
    let cfg = config(
        &dir,
        &dcf,
        "velocity_unit = \"rpm\"\nmax_torque_permille = 3000",
    );
    for out in [
        check(&cfg, &dcf, &[]),
        daemon_run(&cfg, &dir.join("run.mcap"), &[]),
    ] {
        let said = text(&out);
        assert!(!out.status.success(), "{said}");
        for both in [
            "0x6076 = 512871 uNm",
            "0.5129 Nm",
            "0.2380 Nm",
            "drive.rated_torque_mnm",
        ] {
            assert!(said.contains(both), "{both}: {said}");
        }
    }
}

/// `tests/fixtures/configs/NAME`.
fn fixture_config(name: &str) -> PathBuf {
    PathBuf::from(format!(
        "{}/fixtures/configs/{name}",
        env!("CARGO_MANIFEST_DIR")
    ))
}

#[test]
fn the_velocity_unit_the_drive_reports_in_0x60a9_is_read_and_used() {
    let dir = Scratch::new("velocity-unit");
    // Neither config sets drive.velocity_unit: the emulated EPOS4 and C5-E report rpm.
    for name in ["epos4-exp1.toml", "c5e-exp1.toml"] {
        let mcap = dir.join(name.replace(".toml", ".mcap"));
        let args = ["--pace", "lockstep", "--duration", "1"];
        let report = json_ok(&daemon_run(&fixture_config(name), &mcap, &args));
        assert_eq!(report["stop_cause"], "duration", "{name}: {report}");
        let plan = &report["drive"]["plan"];
        assert_eq!(
            plan["scaling"]["velocity_unit"], "1e-3 rev/min (0xFDB44700), from 0x60A9",
            "{name}"
        );
        let per_rad_s = plan["scaling"]["velocity_units_per_rad_s"]
            .as_f64()
            .unwrap();
        assert!(
            (per_rad_s - 60_000.0 / std::f64::consts::TAU).abs() < 1e-9,
            "{name}"
        );
        let warnings = plan["warnings"].as_array().unwrap();
        assert!(
            !warnings
                .iter()
                .any(|w| w.as_str().unwrap().contains("0x60A9")),
            "{name}: {warnings:?}"
        );
        // The controller's velocity is the drive's, in that unit: it follows the step.
        assert!(
            report["final_error_rad"].as_f64().unwrap().abs() < 0.05,
            "{name}: {report}"
        );
    }
}

/// Where `[section]` stands in `eds` (maxon's file, CR LF): its header to its blank line.
fn section(eds: &str, section: &str) -> std::ops::Range<usize> {
    let at = eds
        .find(&format!("[{section}]\r\n"))
        .unwrap_or_else(|| panic!("no [{section}]"));
    at..eds[at..].find("\r\n\r\n").map_or(eds.len(), |e| at + e + 4)
}

#[test]
fn a_drive_that_needs_two_keys_is_refused_once_naming_both() {
    let dir = Scratch::new("two-keys");
    // An EPOS4 without 0x6076 (it has no 0x6072 either), a config setting neither key.
    // (Its listing stays: the reader takes the object as absent, with a warning.)
    let mut epos = commissioned_epos4(&[]);
    epos.replace_range(section(&epos, "6076"), "");
    let eds = file(&dir, "no-6076.eds", &epos);
    let cfg = config(&dir, &eds, "");
    for out in [
        check(&cfg, &eds, &[]),
        daemon_run(&cfg, &dir.join("run.mcap"), &[]),
    ] {
        let said = text(&out);
        assert!(!out.status.success(), "{said}");
        for key in [
            "set drive.rated_torque_mnm to the torque [mNm]",
            "datasheet",
            "set drive.max_torque_permille to the drive's torque limit [per mille",
            "manual",
        ] {
            assert!(said.contains(key), "{key}: {said}");
        }
    }
    let said = text(&daemon_run(&cfg, &dir.join("run.mcap"), &["--overwrite"]));
    assert!(said.contains("(2 to settle, all named here)"), "{said}");
    // With both keys the same drive runs.
    let cfg = config(
        &dir,
        &eds,
        "rated_torque_mnm = 10000\nmax_torque_permille = 3000",
    );
    let report = json_ok(&daemon_run(&cfg, &dir.join("ok.mcap"), &[]));
    hil_tests::assert_stop(&report, "duration");
}

/// The EPOS4's EDS, commissioned (0x6076 10 Nm in uNm, its modes), with `change` made to
/// the text of one entry's section (`("60C2sub2", "AccessType=rww", "AccessType=ro")`).
fn epos4_with(dir: &Path, name: &str, changes: &[(&str, &str, &str)]) -> PathBuf {
    let mut eds = commissioned_epos4(&[("6076", "10000000")]);
    for (name, from, to) in changes {
        let at = section(&eds, name);
        let body = eds[at.clone()].replacen(from, to, 1);
        assert_ne!(body, eds[at.clone()], "[{name}] has no {from}");
        eds.replace_range(at, &body);
    }
    file(dir, name, &eds)
}

/// `check` and a run of the EDS `eds`: both usable, with the same plan; the run's report.
fn checked_and_run(dir: &Path, eds: &Path) -> Value {
    let cfg = config(dir, eds, "max_torque_permille = 3000");
    let checked = json_ok(&check(&cfg, eds, &["--json"]));
    assert_eq!(checked["usable"], true, "{checked}");
    let mcap = dir.join("run.mcap");
    let out = daemon_run(&cfg, &mcap, &["--overwrite"]);
    let report = json_ok(&out);
    hil_tests::assert_stop(&report, "duration");
    let plan = &report["drive"]["plan"];
    // The bring-up says each fallback once, however often it planned again.
    let log = String::from_utf8_lossy(&out.stderr);
    for f in plan["fallbacks"].as_array().unwrap() {
        let line = format!("fallback: {}", f.as_str().unwrap());
        assert_eq!(log.matches(&line).count(), 1, "{line}\n{log}");
    }
    // What check said beforehand is what the bring-up did (a limit the run learnt from
    // the drive's refusal, where check read it from the EDS).
    for list in ["writes", "kept"] {
        assert_eq!(checked["plan"][list], plan[list], "{list}");
    }
    assert_eq!(
        checked["plan"]["fallbacks"].as_array().unwrap().len(),
        plan["fallbacks"].as_array().unwrap().len(),
        "{checked} {plan}"
    );
    report
}

/// The interpolation period the run wrote (0x60C2:01 and the exponent written or kept) [us].
fn interpolation_period_us(plan: &Value, exponent: i8) -> u32 {
    let writes = plan["writes"].as_array().unwrap();
    let value = writes
        .iter()
        .find(|w| w["index"] == 0x60C2 && w["sub"] == 1)
        .and_then(|w| w["value"].as_str())
        .map(|v| u8::from_str_radix(v.trim_start_matches("0x"), 16).unwrap())
        .unwrap();
    can_protocol::profile::interpolation_period_us(value, exponent).unwrap()
}

#[test]
fn a_read_only_interpolation_exponent_is_kept_or_adapted_to() {
    let dir = Scratch::new("read-only-60c2");
    // Read-only at the exponent the daemon wants: not written, said.
    let eds = epos4_with(
        &dir,
        "ro-3.eds",
        &[("60C2sub2", "AccessType=rww", "AccessType=ro")],
    );
    let report = checked_and_run(&dir, &eds);
    let plan = &report["drive"]["plan"];
    assert!(
        plan["kept"][0]
            .as_str()
            .unwrap()
            .contains("0x60C2:02 is read-only and holds -3 already: not written"),
        "{plan}"
    );
    assert_eq!(interpolation_period_us(plan, -3), 1000);
    // Read-only at -4: 0x60C2:01 scaled to it, the interpolation period the SYNC period.
    let eds = epos4_with(
        &dir,
        "ro-4.eds",
        &[
            ("60C2sub2", "AccessType=rww", "AccessType=ro"),
            ("60C2sub2", "DefaultValue=-3", "DefaultValue=-4"),
        ],
    );
    let report = checked_and_run(&dir, &eds);
    let plan = &report["drive"]["plan"];
    assert!(
        plan["fallbacks"].as_array().unwrap().iter().any(|f| f
            .as_str()
            .unwrap()
            .contains("0x60C2:02 is read-only at -4, not -3: 0x60C2:01 = 10 instead")),
        "{plan}"
    );
    assert_eq!(interpolation_period_us(plan, -4), 1000);
}

#[test]
fn a_heartbeat_consumer_entry_too_narrow_for_the_node_id_falls_back() {
    let dir = Scratch::new("limited-1016");
    // 0x1016:01 limited to 65535: no room for the node-ID field of 0x7F012C.
    let eds = epos4_with(
        &dir,
        "hb.eds",
        &[(
            "1016sub1",
            "DefaultValue=0",
            "DefaultValue=0\r\nHighLimit=65535",
        )],
    );
    let report = checked_and_run(&dir, &eds);
    let plan = &report["drive"]["plan"];
    // The run learnt it from the drive's abort (0x06090031: too high); check from the EDS.
    assert!(
        plan["fallbacks"].as_array().unwrap().iter().any(|f| {
            let f = f.as_str().unwrap();
            f.contains("0x1016:01 takes at most 0x7F012B, not 0x7F012C")
                && f.contains("does not watch")
        }),
        "{plan}"
    );
    let cfg = config(&dir, &eds, "max_torque_permille = 3000");
    let said = text(&check(&cfg, &eds, &[]));
    assert!(
        said.contains("fallback: 0x1016:01 takes at most 0xFFFF, not 0x7F012C"),
        "{said}"
    );
    assert!(
        !plan["writes"]
            .as_array()
            .unwrap()
            .iter()
            .any(|w| w["index"] == 0x1016),
        "{plan}"
    );
}
