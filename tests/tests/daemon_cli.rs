//! The `hil-daemon` binary with the embedded emulator: the README's main job, signals, and
//! bad input on the command line.
#![allow(clippy::unwrap_used)] // test code: a panic is the failure report

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, Stdio};

use hil_log::read_messages;
use hil_tests::{Scratch, bin_path, config_with, daemon_run, json_of, refused, run_tool};
use serde_json::Value;

use hil_tests::repo_config as config;

#[test]
fn embedded_run_writes_a_complete_mcap_and_a_json_summary() {
    let dir = Scratch::new("cli-embedded");
    let mcap = dir.join("run.mcap");
    let out = Command::new(bin_path("hil-daemon"))
        .args([
            "run",
            "--config",
            &config("paper-exp2.toml"),
            "--pace",
            "asap",
            "--duration",
            "2",
            "--json",
            "--mcap",
        ])
        .arg(&mcap)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["stop_cause"], "duration");
    assert_eq!(v["cycles"], 2000);
    for key in ["missed_feedback", "overruns", "final_error_rad", "mcap"] {
        assert!(v.get(key).is_some(), "{key}");
    }
    // Every cycle had its feedback: each timed. An asap cycle waits for no deadline, so
    // no wake-up latency was measured, and none is reported as 0.
    let timing = &v["timing_us"];
    for t in ["sync_to_feedback", "compute"] {
        assert_eq!(timing[t]["count"], 2000, "{t}: {v}");
        for s in ["min", "p50", "p99", "max"] {
            assert!(timing[t][s].is_number(), "{t}.{s}: {v}");
        }
    }
    assert_eq!(timing["wake_latency"]["count"], 0, "{v}");
    for s in ["min", "p50", "p99", "max"] {
        assert!(timing["wake_latency"][s].is_null(), "wake_latency.{s}: {v}");
    }
    // What the benchmarks read: loop wall time and CPU time per thread.
    assert!(v["loop_wall_s"].as_f64().unwrap() > 0.0, "{v}");
    // ... and the wall until the logs were finished, which comes after the loop's end.
    assert!(
        v["logs_finished_wall_s"].as_f64() > v["loop_wall_s"].as_f64(),
        "{v}"
    );
    // Virtual time: 2000 cycles of 1 ms.
    let sim = v["simulated_s"].as_f64().unwrap();
    assert!((sim - 2.0).abs() < 1e-9, "{v}");
    for cpu in ["cycle_thread", "emulator_thread", "process"] {
        assert!(v["cpu_s"][cpu].as_f64().unwrap() > 0.0, "cpu_s.{cpu}: {v}");
    }
    assert!(v["cpu_s"]["process"].as_f64() > v["cpu_s"]["cycle_thread"].as_f64());
    // The host's steal over the run, one entry per CPU of /proc/stat (0 on bare metal).
    let steal = v["steal_ms"].as_array().expect("steal_ms");
    let cpus = std::fs::read_to_string("/proc/stat")
        .unwrap()
        .lines()
        .filter(|l| l.starts_with("cpu") && l.as_bytes()[3].is_ascii_digit())
        .count();
    assert_eq!(steal.len(), cpus, "{v}");
    assert!(
        steal
            .iter()
            .all(|ms| ms.as_f64().is_some_and(|ms| ms >= 0.0)),
        "{v}"
    );
    let back = read_messages(&std::fs::read(&mcap).unwrap()).unwrap();
    assert!(!back.truncated);
    for topic in [
        "/control/cycle",
        "/loop/timing",
        "/daemon/can/tx",
        "/daemon/can/rx",
        "/drive/state",
        "/log",
    ] {
        assert!(
            back.messages.iter().any(|(t, _, _)| t == topic),
            "{topic} missing"
        );
    }
    // analyze reads it back.
    let out = Command::new(bin_path("hil-daemon"))
        .arg("analyze")
        .arg(&mcap)
        .arg("--json")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let a: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(a["cycles"], 2000);
    assert_eq!(a["truncated"], false);
    for key in [
        "rise_time_s",
        "overshoot_percent",
        "settling_time_s",
        "final_error_rad",
        "limit_cycle",
        "wake_latency_us",
        "missed_feedback",
        "overruns",
    ] {
        assert!(a.get(key).is_some(), "{key}");
    }
    // Read back from /loop/timing: the same, no wake-up measured.
    assert_eq!(a["wake_latency_us"]["count"], 0, "{a}");
    assert!(a["wake_latency_us"]["p99"].is_null(), "{a}");
    assert_eq!(a["sync_to_feedback_us"]["count"], 2000, "{a}");
    // The embedded emulator's truth sits beside it; with it, analyze gives the time per
    // partition and the plot the load and the gap.
    let emu = dir.join("run-emulator.mcap");
    assert_eq!(v["emulator_mcap"], emu.to_str().unwrap());
    let a = hil_tests::analyze(&mcap, Some(&emu));
    let total: f64 = ["BM-low", "BM-high", "CM-low", "CM-high"]
        .iter()
        .map(|p| a["partitions"][p]["fraction"].as_f64().unwrap())
        .sum();
    assert!((total - 1.0).abs() < 1e-9, "{a}");
    let png = dir.join("run.png");
    let out = Command::new(bin_path("hil-daemon"))
        .arg("analyze")
        .arg(&mcap)
        .arg(&emu)
        .arg("--plot")
        .arg(&png)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let bytes = std::fs::read(&png).unwrap();
    assert!(
        bytes.starts_with(b"\x89PNG\r\n\x1a\n") && bytes.len() > 10_000,
        "a real PNG"
    );
    // A plot into a directory that does not exist: said at once, naming it.
    let nowhere = dir.join("no-such-dir").join("run.png");
    let out = hil_tests::hil_daemon(&[
        "analyze".as_ref(),
        mcap.as_os_str(),
        "--plot".as_ref(),
        nowhere.as_os_str(),
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("no such directory") && err.contains("no-such-dir"),
        "{err}"
    );
    let junk = dir.join("junk.mcap");
    std::fs::write(&junk, b"not an mcap").unwrap();
    let out = Command::new(bin_path("hil-daemon"))
        .arg("analyze")
        .arg(&junk)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("not an MCAP file"), "{err}");
    // Each cause said once, though the error also carries it as its source.
    assert_eq!(err.matches("Bad magic number").count(), 1, "{err}");
    let out = hil_tests::hil_daemon(&["analyze".as_ref(), dir.join("nope.mcap").as_os_str()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("nope.mcap"), "{err}");
    assert_eq!(err.matches("no such file").count(), 1, "{err}");
    // The text report says how fast a virtual-time run went.
    let cfg = config("paper-exp2.toml");
    let mcap = mcap.to_str().unwrap();
    let out = hil_tests::hil_daemon(&[
        "run",
        "--config",
        &cfg,
        "--pace",
        "lockstep",
        "--duration",
        "0.25",
        "--overwrite",
        "--mcap",
        mcap,
    ]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}");
    assert!(
        text.contains("speed: 0.250 s simulated in") && text.contains("x real time"),
        "{text}"
    );
}

#[test]
fn sigint_and_sigterm_end_in_the_safe_stop() {
    for (sig, cause, code) in [("-INT", "sigint", 130), ("-TERM", "sigterm", 143)] {
        let dir = Scratch::new("cli-signal");
        let mcap = dir.join("s.mcap");
        // A debug build at 1 kHz beside the other tests misses feedback now and then; only
        // the signal may end this run (seen once: a stop before the signal).
        let cfg = dir.join("signal.toml");
        std::fs::write(
            &cfg,
            std::fs::read_to_string(config("paper-exp2.toml")).unwrap()
                + "\n[limits]\nmax_missed_feedback = 1000000\ndrive_heartbeat_ms = 1000\nmaster_heartbeat_ms = 1000\n",
        )
        .unwrap();
        let mut child = Command::new(bin_path("hil-daemon"))
            .args([
                "run",
                "--config",
                cfg.to_str().unwrap(),
                // Open-ended: only the signal ends it.
                "--duration",
                "inf",
                "--json",
                "--mcap",
            ])
            .arg(&mcap)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        // Synchronise on the daemon's own report that the cycle is about to start.
        let stderr = BufReader::new(child.stderr.take().unwrap());
        let mut lines = stderr.lines();
        for line in lines.by_ref() {
            if line.unwrap().contains("drive enabled in CST") {
                break;
            }
        }
        run_tool("kill", &[sig, &child.id().to_string()]);
        std::thread::spawn(move || lines.for_each(drop));
        let out = child.wait_with_output().unwrap();
        assert_eq!(out.status.code(), Some(code), "{sig}");
        let v: Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(v["stop_cause"], cause);
        assert_eq!(v["stop_confirmed"], true);
        // Realtime: plant time is the wall's, no speed to report.
        assert_eq!(v["simulated_s"], Value::Null, "{v}");
        assert!(
            !read_messages(&std::fs::read(&mcap).unwrap())
                .unwrap()
                .truncated
        );
    }
}

#[test]
fn bad_command_lines_and_configs_are_clear_errors_and_leave_nothing() {
    let dir = Scratch::new("cli-bad");
    let mcap = dir.join("never.mcap");
    let m = mcap.to_str().unwrap();
    let exp2 = config("paper-exp2.toml");
    let bad = dir.join("bad.toml");
    std::fs::write(
        &bad,
        "[cycle]\nperiod_us = 0\n[controller]\ndesign = \"CM-low\"\n",
    )
    .unwrap();
    let bad = bad.to_str().unwrap();
    // A follower of another SYNC producer, with the embedded drive: no producer there.
    let follower = config_with(&dir, "paper-exp2.toml", "")
        .to_str()
        .unwrap()
        .to_owned();
    let text = std::fs::read_to_string(&follower).unwrap();
    std::fs::write(
        &follower,
        text.replace(
            "period_us = 1000\n",
            "period_us = 1000\nsync_producer = false\n",
        ),
    )
    .unwrap();
    // (the flag and its value, or the config, and what the error must name)
    let cases: [(&[&str], &str); 6] = [
        (&["--config", &exp2, "--node-id", "200"], "200"),
        (&["--config", &exp2, "--pace", "fast"], "fast"),
        (&["--config", &exp2, "--duration", "-1"], "--duration"),
        (&["--config", &exp2, "--iface", "nosuchcan9"], "nosuchcan9"),
        (&["--config", bad], "cycle.period_us = 0"),
        (
            &["--config", &follower],
            "cycle.sync_producer = false follows another SYNC producer on an interface",
        ),
    ];
    for (args, needle) in cases {
        let mut full = vec!["run"];
        full.extend_from_slice(args);
        full.extend_from_slice(&["--mcap", m]);
        // No MCAP is left behind by a run that never started.
        refused("hil-daemon", &full, needle, &mcap);
    }
}

#[test]
fn cycle_records_off_leaves_an_mcap_without_per_cycle_records() {
    let dir = Scratch::new("cli-no-records");
    let cfg = dir.join("quiet.toml");
    let text = std::fs::read_to_string(config("paper-exp2.toml")).unwrap();
    std::fs::write(&cfg, text + "\n[logging]\ncycle_records = false\n").unwrap();
    let mcap = dir.join("quiet.mcap");
    let out = Command::new(bin_path("hil-daemon"))
        .args([
            "run",
            "--pace",
            "asap",
            "--duration",
            "0.5",
            "--json",
            "--config",
        ])
        .arg(&cfg)
        .arg("--mcap")
        .arg(&mcap)
        .output()
        .unwrap();
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    hil_tests::assert_stop(&v, "duration");
    assert_eq!(v["cycles"], 500);
    assert!(v["emulator_mcap"].is_null(), "{v}");
    assert!(!dir.join("quiet-emulator.mcap").exists());
    let back = read_messages(&std::fs::read(&mcap).unwrap()).unwrap();
    assert!(!back.truncated);
    let topics: std::collections::BTreeSet<&str> =
        back.messages.iter().map(|(t, _, _)| t.as_str()).collect();
    for per_cycle in ["/control/cycle", "/loop/timing", "/daemon/can/tx"] {
        assert!(!topics.contains(per_cycle), "{per_cycle} in {topics:?}");
    }
    assert!(topics.contains("/log"), "{topics:?}");
}

/// `logging.frames = false` and `logging.plant_events = false` each leave out their
/// topics, and only those: every other topic has the same count as with everything on.
#[test]
fn frames_and_plant_events_off_leave_out_only_their_topics() {
    let dir = Scratch::new("cli-no-frames");
    let text = std::fs::read_to_string(config("paper-exp2.toml")).unwrap();
    let topics = |mcap: &std::path::Path| -> std::collections::BTreeMap<String, usize> {
        let back = read_messages(&std::fs::read(mcap).unwrap()).unwrap();
        assert!(!back.truncated);
        let mut n = std::collections::BTreeMap::new();
        for (t, _, _) in back.messages {
            *n.entry(t).or_insert(0) += 1;
        }
        n
    };
    let run = |name: &str, logging: &str| {
        let cfg = dir.join(format!("{name}.toml"));
        std::fs::write(&cfg, format!("{text}\n[logging]\n{logging}\n")).unwrap();
        let mcap = dir.join(format!("{name}.mcap"));
        let out = Command::new(bin_path("hil-daemon"))
            .args([
                "run",
                "--pace",
                "lockstep",
                "--duration",
                "0.5",
                "--json",
                "--config",
            ])
            .arg(&cfg)
            .arg("--mcap")
            .arg(&mcap)
            .output()
            .unwrap();
        let v: Value = serde_json::from_slice(&out.stdout).unwrap();
        hil_tests::assert_stop(&v, "duration");
        let emulator = std::path::PathBuf::from(v["emulator_mcap"].as_str().unwrap());
        (topics(&mcap), topics(&emulator))
    };
    let (d_on, e_on) = run("all", "frames = true\nplant_events = true");
    // Experiment 2 chatters across the gap: some 750 plant events in 0.5 s.
    assert!(e_on["/plant/event"] >= 500, "{e_on:?}");
    for (name, logging, left_out) in [
        (
            "frames-off",
            "frames = false",
            &[
                "/daemon/can/rx",
                "/daemon/can/tx",
                "/emulator/can/rx",
                "/emulator/can/tx",
            ][..],
        ),
        ("events-off", "plant_events = false", &["/plant/event"][..]),
    ] {
        let (d_off, e_off) = run(name, logging);
        for t in left_out {
            let on = if t.starts_with("/daemon") {
                &d_on
            } else {
                &e_on
            };
            assert!(on[*t] >= 500, "{name}: {t}: {on:?}");
            assert!(
                !d_off.contains_key(*t) && !e_off.contains_key(*t),
                "{name}: {t}"
            );
        }
        // Everything else is as it was: the same count on every other topic (but the
        // frames, which include the tokio side's heartbeats, sent by the wall clock).
        for (on, off) in [(&d_on, &d_off), (&e_on, &e_off)] {
            for (t, n) in on.iter().filter(|(t, _)| {
                !left_out.contains(&t.as_str()) && !t.contains("/can/") && *t != "/log"
            }) {
                assert_eq!(off.get(t), Some(n), "{name}: {t}");
            }
        }
    }
}

/// Bad EDS files, `[drive]` and `[emulator.values]` keys, and `check`/`probe` flags: each
/// a non-zero exit naming what was wrong, and no file written.
/// `check --beside`: another axis's daemon config on the same bus. Set up as it should be,
/// its PDOs add to the load and the drive stays usable; on the first daemon's node-IDs,
/// each clash is named with both files; a config that cannot be read is an error naming it.
#[test]
fn check_beside_adds_the_other_axes_load_and_checks_their_setup_together() {
    let dir = Scratch::new("cli-check-beside");
    let eds = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/fixtures/eds/maxon-epos4-50-5.eds"
    );
    let first = config_with(
        &dir,
        "paper-exp2.toml",
        "[drive]\nmax_torque_permille = 3000\n",
    );
    let first = first.to_str().unwrap();
    let text = std::fs::read_to_string(first).unwrap();
    assert!(text.contains("[cycle]\n"));
    // A follower of the first one's SYNC, `extra` appended to its [drive] table.
    let second = |name: &str, extra: &str| {
        let p = dir.join(name);
        let t = text.replace("[cycle]\n", "[cycle]\nsync_producer = false\n");
        std::fs::write(&p, format!("{t}{extra}")).unwrap();
        p.to_str().unwrap().to_owned()
    };
    let check = |beside: &str| {
        let out = hil_tests::hil_daemon(&[
            "check", "--config", first, "--eds", eds, "--beside", beside, "--json",
        ]);
        (out.status.code(), json_of(&out))
    };
    let alone = json_of(&hil_tests::hil_daemon(&[
        "check", "--config", first, "--eds", eds, "--json",
    ]));
    assert_eq!(alone["usable"], true, "{alone}");
    assert_eq!(alone["shared_bus"], Value::Null);
    let ok = second("axis2.toml", "node_id = 2\n[bus]\nmaster_node_id = 126\n");
    assert!(text.trim_end().ends_with("max_torque_permille = 3000"));
    let (code, r) = check(&ok);
    assert_eq!((code, &r["usable"]), (Some(0), &Value::Bool(true)), "{r}");
    assert_eq!(r["shared_bus"]["axes"], 2, "{r}");
    let (one, two) = (
        alone["bus"]["load_worst"].as_f64().unwrap(),
        r["shared_bus"]["load_worst"].as_f64().unwrap(),
    );
    assert!(two > 1.8 * one && two < 2.0 * one, "{one} {two}");
    // A follower's config checked alone has no SYNC producer beside it to check.
    let alone_follower = json_of(&hil_tests::hil_daemon(&[
        "check", "--config", &ok, "--eds", eds, "--json",
    ]));
    assert_eq!(alone_follower["usable"], true, "{alone_follower}");
    let clash = second("clash.toml", "");
    let (code, r) = check(&clash);
    assert_eq!(code, Some(1), "{r}");
    let missing = r["plan"]["missing"].to_string();
    for m in [
        format!("drive.node_id = 1 in {first} and in {clash}"),
        format!("bus.master_node_id = 127 in {first} and in {clash}"),
    ] {
        assert!(missing.contains(&m), "{m} in {missing}");
    }
    let nowhere = dir.join("nowhere.toml");
    refused(
        "hil-daemon",
        &[
            "check",
            "--config",
            first,
            "--eds",
            eds,
            "--beside",
            nowhere.to_str().unwrap(),
        ],
        "nowhere.toml",
        &dir.join("never"),
    );
}

#[test]
fn bad_eds_files_drive_keys_and_probe_flags_are_clear_errors() {
    let dir = Scratch::new("cli-bad-eds");
    let out = dir.join("never.eds");
    let o = out.to_str().unwrap();
    let exp1 = config("paper-exp1.toml");
    let write = |name: &str, text: &str| {
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        p.to_str().unwrap().to_owned()
    };
    let broken = write(
        "broken.eds",
        "[FileInfo]\nEDSVersion=4.0\n[1000]\nParameterName=Device type\nObjectType=0x7\nAccessType=ro\n",
    );
    let not_a_number = write(
        "nan.eds",
        "[1000]\nParameterName=Device type\nObjectType=0x7\nDataType=0x7\nAccessType=ro\nDefaultValue=banana\n",
    );
    let missing = dir.join("missing.eds");
    let missing = missing.to_str().unwrap();
    let with = |name: &str, extra: &str| {
        let text = std::fs::read_to_string(&exp1).unwrap();
        write(name, &format!("{text}\n{extra}"))
    };
    let bad_value = with("bad-value.toml", "[emulator.values]\n\"0x9999\" = 1\n");
    let bad_type = with("bad-type.toml", "[emulator.values]\n\"0x6072\" = -5\n");
    let bad_unit = with("bad-unit.toml", "[drive]\nvelocity_unit = \"furlongs\"\n");
    let bad_expect = with("bad-expect.toml", "[drive.expect]\nvendor = 1\n");
    let bad_prefix = with(
        "bad-prefix.toml",
        "[drive]\nvelocity_unit = \"factor\"\nvelocity_prefix = -3\n",
    );

    // The emulator: nothing exported for a file it cannot read.
    for (args, needle) in [
        (vec!["--eds", broken.as_str()], "line 3: [1000] DataType"),
        (
            vec!["--eds", not_a_number.as_str()],
            "`banana` is not a number",
        ),
        (vec!["--eds", missing], "missing.eds"),
    ] {
        let mut full = vec!["--config", exp1.as_str()];
        full.extend(args);
        full.extend(["--export-eds", o]);
        refused("plant-emulator", &full, needle, &out);
    }
    refused(
        "plant-emulator",
        &["--config", &bad_value, "--export-eds", o],
        "emulator.values.\"0x9999\": the drive has no object 0x9999:00",
        &out,
    );
    refused(
        "plant-emulator",
        &["--config", &bad_type, "--export-eds", o],
        "emulator.values.\"0x6072\"",
        &out,
    );
    // The daemon: `check` and `run` name the file, the line, the key.
    refused(
        "hil-daemon",
        &["check", "--config", &exp1, "--eds", &broken],
        "line 3: [1000] DataType",
        &out,
    );
    refused(
        "hil-daemon",
        &["check", "--config", &exp1, "--eds", missing],
        "missing.eds",
        &out,
    );
    for (cfg, needle) in [
        (&bad_value, "emulator.values.\"0x9999\""),
        (&bad_unit, "furlongs"),
        (&bad_expect, "vendor"),
        (&bad_prefix, "drive.velocity_prefix"),
    ] {
        refused(
            "hil-daemon",
            &["check", "--config", cfg, "--eds", &broken],
            needle,
            &out,
        );
        refused(
            "hil-daemon",
            &["run", "--config", cfg, "--mcap", o],
            needle,
            &out,
        );
    }
    // probe: one of --node-id and --scan, not both; a missing interface is named.
    refused(
        "hil-daemon",
        &["probe", "--iface", "vcan0"],
        "--node-id",
        &out,
    );
    refused(
        "hil-daemon",
        &["probe", "--iface", "vcan0", "--node-id", "1", "--scan"],
        "--scan",
        &out,
    );
    refused(
        "hil-daemon",
        &["probe", "--iface", "vcan0", "--node-id", "0"],
        "0",
        &out,
    );
    refused(
        "hil-daemon",
        &["probe", "--iface", "nosuchcan9", "--scan"],
        "nosuchcan9",
        &out,
    );
}

/// The systemd unit in the repo verifies (`systemd-analyze verify`), with its programs
/// where this machine has them; and `rt-check` reports every item.
#[test]
fn the_systemd_unit_verifies_and_rt_check_reports() {
    let dir = Scratch::new("cli-systemd");
    let unit = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../configs/systemd/hil-daemon@.service"
    ))
    .unwrap();
    let ip = ["/sbin/ip", "/usr/sbin/ip", "/bin/ip", "/usr/bin/ip"]
        .into_iter()
        .find(|p| std::path::Path::new(p).exists())
        .expect("iproute2's ip");
    let daemon = bin_path("hil-daemon");
    let text = unit
        .replace("/usr/local/bin/hil-daemon", daemon.to_str().unwrap())
        .replace("/sbin/ip", ip);
    let path = dir.join("hil-daemon@paper-exp2.service");
    std::fs::write(&path, text).unwrap();
    let out = Command::new("systemd-analyze")
        .args(["verify", "--man=no"])
        .arg(&path)
        .output()
        .expect("systemd-analyze (tests/run.sh installs systemd)");
    let said = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{said}");
    assert!(!said.contains("Unknown key"), "{said}");
    let out = Command::new(bin_path("hil-daemon"))
        .args(["rt-check", "--json"])
        .output()
        .unwrap();
    assert!(out.status.success());
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    let items: Vec<&str> = v["findings"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f["item"].as_str().unwrap())
        .collect();
    assert_eq!(
        items,
        [
            "SCHED_FIFO",
            "mlockall",
            "PREEMPT_RT kernel",
            "isolated CPUs",
            "steal time",
            "timer slack"
        ]
    );
    // cycle.cpu pins the cycle thread; a CPU the machine lacks is refused by name.
    let text = std::fs::read_to_string(config("paper-exp2.toml")).unwrap();
    for (cpu, ok) in [(0, true), (4096, false)] {
        let cfg = dir.join(format!("cpu-{cpu}.toml"));
        let text = text.replace("[cycle]\n", &format!("[cycle]\ncpu = {cpu}\n"));
        std::fs::write(&cfg, text).unwrap();
        let out = Command::new(bin_path("hil-daemon"))
            .args([
                "run",
                "--pace",
                "asap",
                "--duration",
                "0.1",
                "--json",
                "--config",
            ])
            .arg(&cfg)
            .arg("--mcap")
            .arg(dir.join("cpu.mcap"))
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        if ok {
            assert!(out.status.success(), "{err}");
            assert!(err.contains("cycle thread pinned to CPU 0"), "{err}");
        } else {
            assert_eq!(out.status.code(), Some(1), "{err}");
            assert!(err.contains("cycle.cpu = 4096"), "{err}");
        }
    }
    let bad = Command::new(bin_path("hil-daemon"))
        .args(["rt-check", "--priority", "100"])
        .output()
        .unwrap();
    assert_eq!(bad.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("100"));
}

/// Two runs of one config keep both logs (names with the start time); an explicit
/// `--mcap` that exists is refused, naming it, unless `--overwrite`.
#[test]
fn no_run_overwrites_another_runs_log() {
    let dir = Scratch::new("cli-no-overwrite");
    let run = |extra: &[&str]| {
        Command::new(bin_path("hil-daemon"))
            .current_dir(&dir)
            .args([
                "run",
                "--pace",
                "asap",
                "--duration",
                "0.2",
                "--json",
                "--config",
            ])
            .arg(config("paper-exp2.toml"))
            .args(extra)
            .output()
            .unwrap()
    };
    let (a, b) = (run(&[]), run(&[]));
    let path = |o: &std::process::Output| -> String {
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let v: Value = serde_json::from_slice(&o.stdout).unwrap();
        v["mcap"].as_str().unwrap().to_owned()
    };
    let (pa, pb) = (path(&a), path(&b));
    assert_ne!(pa, pb, "two runs, two logs");
    for p in [&pa, &pb] {
        assert!(
            p.starts_with("runs/paper-exp2-") && p.ends_with(".mcap"),
            "{p}"
        );
        // runs/paper-exp2-YYYYMMDDTHHMMSSZ[-n].mcap
        let stamp = &p["runs/paper-exp2-".len()..];
        assert!(
            stamp.len() >= 16 && &stamp[8..9] == "T" && &stamp[15..16] == "Z",
            "{p}"
        );
        assert!(dir.join(p).exists(), "{p}");
        assert!(
            dir.join(p.replace(".mcap", "-emulator.mcap")).exists(),
            "{p}"
        );
    }
    // An explicit path that exists: refused, nothing touched; --overwrite replaces it.
    let before = std::fs::metadata(dir.join(&pa)).unwrap().len();
    let refused = run(&["--mcap", &pa]);
    assert_eq!(refused.status.code(), Some(1));
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(err.contains(&pa) && err.contains("--overwrite"), "{err}");
    assert_eq!(std::fs::metadata(dir.join(&pa)).unwrap().len(), before);
    let replaced = run(&["--mcap", &pa, "--overwrite"]);
    assert_eq!(path(&replaced), pa);
}

/// The cycle path allocates nothing once its first cycle is done, in every pace (the
/// binary's allocator counts the cycle thread's allocations; lockstep runs the drive on
/// the cycle thread too).
#[test]
fn the_cycle_allocates_nothing_after_its_first_cycle() {
    let dir = Scratch::new("cli-no-alloc");
    for (pace, config_name) in [
        ("asap", "paper-exp2.toml"),
        ("lockstep", "paper-exp1.toml"),
        ("realtime", "paper-exp2.toml"),
    ] {
        // Slack for a loaded machine: what is counted is allocations, not deadlines.
        let cfg = config_with(&dir, config_name, "[limits]\nmax_missed_feedback = 1000000");
        let v = json_of(&daemon_run(
            &cfg,
            &dir.join(format!("{pace}.mcap")),
            &["--pace", pace, "--duration", "0.6"],
        ));
        // What is counted is allocations after the first cycle, so what the run must have
        // is cycles after its first. asap and lockstep run on virtual time: every period
        // of the 0.6 s is a cycle. Realtime skips the periods a loaded host overran (284
        // cycles of 600 once, the host stealing 100 ms): every period is a cycle or a
        // skipped one, however few cycles the host left.
        let cycles = v["cycles"].as_u64().unwrap();
        if pace == "realtime" {
            assert!(cycles >= 2, "{pace}: {v}");
            let periods = cycles + v["overruns"].as_u64().unwrap();
            assert!(periods >= 600, "{pace}: {cycles} cycles and skips: {v}");
        } else {
            assert_eq!(cycles, 600, "{pace}: {v}");
        }
        assert_eq!(v["cycle_allocations"], 0, "{pace}: {v}");
    }
}

/// The cycle thread's system calls per cycle, counted with strace and printed (a figure,
/// not a timing): in steady state only the clock's sleep and the frame I/O (on the
/// in-process bus, its futex waits and wakes) come once a cycle or more; whatever else
/// the thread calls is set-up, a handful in all.
#[test]
fn the_cycle_thread_makes_no_system_call_but_the_clock_and_the_frames() {
    let dir = Scratch::new("cli-syscalls");
    let cfg = config_with(
        &dir,
        "paper-exp2.toml",
        "[limits]\nmax_missed_feedback = 1000000\n[logging]\ncycle_records = false",
    );
    let out = Command::new("strace")
        .arg("-f")
        .arg("-ff")
        .arg("-o")
        .arg(dir.join("t"))
        .arg(bin_path("hil-daemon"))
        .args([
            "run",
            "--pace",
            "realtime",
            "--duration",
            "1",
            "--json",
            "--config",
        ])
        .arg(&cfg)
        .arg("--mcap")
        .arg(dir.join("s.mcap"))
        .output()
        .unwrap_or_else(|e| panic!("strace (tests/run.sh installs it): {e}"));
    let v: Value = serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&out.stderr)));
    // A figure per cycle: however many cycles the host left (strace slows every call).
    let cycles = v["cycles"].as_u64().unwrap();
    assert!(cycles > 0, "{v}");
    // The cycle thread's trace: the one that named itself hil-cycle.
    let trace = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.file_name().unwrap().to_string_lossy().starts_with("t."))
        .map(|p| std::fs::read_to_string(p).unwrap())
        .find(|t| t.contains("\"hil-cycle\""))
        .expect("the cycle thread's trace");
    let mut counts: std::collections::BTreeMap<String, u64> = Default::default();
    for line in trace.lines() {
        if let Some(name) = line
            .split('(')
            .next()
            .filter(|n| n.chars().all(|c| c.is_ascii_alphanumeric() || c == '_'))
        {
            *counts.entry(name.to_owned()).or_default() += 1;
        }
    }
    let mut figure = String::new();
    for (name, n) in &counts {
        figure.push_str(&format!(
            "  {name:<18} {n:>7}  {:.2} per cycle\n",
            *n as f64 / cycles as f64
        ));
    }
    let figure_text = format!(
        "cycle thread, {cycles} cycles at 1 kHz (realtime, in-process bus, strace):\n{figure}"
    );
    eprintln!("{figure_text}");
    // tests/run.sh prints it after the suite: a figure for the log, not a pass mark.
    std::fs::write(
        Path::new(env!("CARGO_TARGET_TMPDIR")).join("cycle-syscalls.txt"),
        &figure_text,
    )
    .unwrap();
    let allowed = [
        "clock_nanosleep",
        // The clock: a system call only where the vDSO cannot read it (some VM clocksources).
        "clock_gettime",
        "futex",
        "ppoll",
        "recvmsg",
        "recvfrom",
        "read",
        "sendto",
        "write",
        "sched_yield",
    ];
    for (name, n) in &counts {
        assert!(
            allowed.contains(&name.as_str()) || *n * 10 < cycles,
            "{name} {n} times in {cycles} cycles: not the clock or the frames\n{figure}"
        );
    }
    assert!(
        counts.get("clock_nanosleep").copied().unwrap_or(0) * 10 >= cycles * 9,
        "{figure}"
    );
}

/// `cycle.cpu_dma_latency_us = 0` holds the kernel's CPU latency request for the run: read
/// back from `/dev/cpu_dma_latency` while it runs (root); without root the daemon says it
/// could not, and runs on.
#[test]
fn the_cpu_latency_request_is_held_for_the_run() {
    let dir = Scratch::new("cli-cpu-latency");
    let text = std::fs::read_to_string(config("paper-exp2.toml")).unwrap();
    let cfg = dir.join("l.toml");
    std::fs::write(
        &cfg,
        text.replace("[cycle]\n", "[cycle]\ncpu_dma_latency_us = 0\n"),
    )
    .unwrap();
    let mut child = Command::new(bin_path("hil-daemon"))
        .args([
            "run",
            "--pace",
            "realtime",
            "--duration",
            "600",
            "--json",
            "--config",
        ])
        .arg(&cfg)
        .arg("--mcap")
        .arg(dir.join("l.mcap"))
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(child.stderr.take().unwrap()).lines();
    let said = lines
        .by_ref()
        .map_while(Result::ok)
        .find(|l| l.contains("cpu_dma_latency") || l.contains("CPU wake-up latency"))
        .expect("the daemon says what became of the request");
    let read_back = || -> Option<i32> {
        let b = std::fs::read("/dev/cpu_dma_latency").ok()?;
        Some(i32::from_ne_bytes(b.get(..4)?.try_into().ok()?))
    };
    if said.contains("held at 0 us") {
        assert_eq!(
            read_back(),
            Some(0),
            "the kernel's latency target during the run"
        );
    } else {
        assert!(said.contains("not held"), "{said}");
        assert!(
            read_back().is_none()
                || std::fs::OpenOptions::new()
                    .write(true)
                    .open("/dev/cpu_dma_latency")
                    .is_err()
        );
    }
    // Stopped once in control (its signal handlers are in place by then).
    assert!(
        lines
            .by_ref()
            .map_while(Result::ok)
            .any(|l| l.contains("the drive is under control"))
    );
    run_tool("kill", &["-INT", &child.id().to_string()]);
    // Drain so the daemon never blocks on a full pipe while it stops.
    for _ in lines.by_ref() {}
    assert_eq!(child.wait().unwrap().code(), Some(130));
}

/// A drive that refuses the bring-up (no CST in 0x6502) leaves a complete log holding the
/// SDO exchange up to the refusal, as a run's log holds its bring-up: on a real drive the
/// only record of what it answered.
#[test]
fn a_refused_bring_up_leaves_its_sdo_exchange_in_the_log() {
    let dir = Scratch::new("cli-refused-bring-up");
    let cfg = config_with(
        &dir,
        "paper-exp2.toml",
        "[emulator.values]\n\"0x6502\" = 0x1",
    );
    let mcap = dir.join("refused.mcap");
    let out = daemon_run(&cfg, &mcap, &["--pace", "lockstep"]);
    assert_eq!(out.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("does not support cyclic synchronous torque"),
        "{stderr}"
    );
    let back = read_messages(&std::fs::read(&mcap).unwrap()).unwrap();
    assert!(!back.truncated);
    let heard: Vec<&str> = back
        .messages
        .iter()
        .filter(|(t, _, _)| t == "/daemon/can/rx")
        .map(|(_, _, j)| j.as_str())
        .collect();
    // The read of 0x6502 and the drive's answer: 0x00000001, no bit 9.
    for frame in ["601#4002650000000000", "581#4302650001000000"] {
        let text = format!("\"text\":\"{frame}\"");
        assert!(
            heard.iter().any(|j| j.contains(&text)),
            "{frame} in {heard:?}"
        );
    }
}

/// A step that comes later (`reference.start_s = 2`) settles in the time after it, as one
/// at the start does: the wait before it is not settling time (rise time and overshoot
/// were already measured from it).
#[test]
fn settling_time_is_counted_from_the_step() {
    let dir = Scratch::new("late-step");
    let at = |start_s: f64, seconds: &str| {
        let sub = dir.join(format!("start-{start_s}"));
        std::fs::create_dir_all(&sub).unwrap();
        let text = std::fs::read_to_string(config("robust-1khz.toml"))
            .unwrap()
            .replace(
                "[reference]\n",
                &format!("[reference]\nstart_s = {start_s:?}\n"),
            );
        let cfg = sub.join("c.toml");
        std::fs::write(&cfg, text).unwrap();
        json_of(&daemon_run(
            &cfg,
            &sub.join("r.mcap"),
            &["--pace", "lockstep", "--duration", seconds],
        ));
        hil_tests::analyze(&sub.join("r.mcap"), None)
    };
    let (now, later) = (at(0.0, "6"), at(2.0, "8"));
    let settling = |a: &Value| a["settling_time_s"].as_f64().unwrap();
    assert!(settling(&now) < 4.0, "{now}");
    assert!(
        (settling(&later) - settling(&now)).abs() < 0.01,
        "{} after a step at 2 s, {} after one at 0",
        settling(&later),
        settling(&now)
    );
    assert_eq!(later["rise_time_s"], now["rise_time_s"]);
}

/// A drive that takes its time to change mode (`[emulator.quirks] mode_switch_ms`) is
/// waited for, and the wait logged; one slower than `limits.mode_switch_timeout_ms` is a
/// refused bring-up that names the key, with its log finished.
#[test]
fn a_drive_slow_to_change_mode_is_waited_for_up_to_the_configured_limit() {
    let dir = Scratch::new("cli-mode-switch");
    let slow = config_with(
        &dir,
        "paper-exp2.toml",
        "[emulator.quirks]\nmode_switch_ms = 300",
    );
    let out = daemon_run(
        &slow,
        &dir.join("slow.mcap"),
        &["--pace", "lockstep", "--duration", "0.2"],
    );
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(
        stderr.contains("node 1 confirmed cyclic synchronous torque in 0x6061 after 0.")
            && stderr.contains("(it showed 0 (no mode) meanwhile)"),
        "{stderr}"
    );

    let too_slow = config_with(
        &dir,
        "paper-exp2.toml",
        "[emulator.quirks]\nmode_switch_ms = 5000\n[limits]\nmode_switch_timeout_ms = 200",
    );
    let mcap = dir.join("too-slow.mcap");
    let out = daemon_run(
        &too_slow,
        &mcap,
        &["--pace", "lockstep", "--duration", "0.2"],
    );
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains("did not confirm cyclic synchronous torque within 0.")
            && stderr.contains("= 0 (no mode)")
            && stderr.contains("limits.mode_switch_timeout_ms"),
        "{stderr}"
    );
    assert!(
        !read_messages(&std::fs::read(&mcap).unwrap())
            .unwrap()
            .truncated
    );
}

/// `NAME ARGS --help` of a workspace binary.
fn help(name: &str, args: &[&str]) -> String {
    let out = Command::new(bin_path(name))
        .args(args)
        .arg("--help")
        .output()
        .unwrap();
    assert!(out.status.success(), "{name} {args:?} --help");
    String::from_utf8(out.stdout).unwrap()
}

/// The long flags of a `--help` text's options (`--help` and `--version` aside).
fn help_flags(text: &str) -> Vec<String> {
    text.lines()
        .map(str::trim_start)
        .filter(|l| l.starts_with('-'))
        .filter_map(|l| {
            let long = l.split([',', ' ', '=']).find(|w| w.starts_with("--"))?;
            (long != "--help" && long != "--version").then(|| long.to_string())
        })
        .collect()
}

/// The `--flags` a reference page's heading names.
fn heading_flags(heading: &str) -> Vec<String> {
    heading
        .split(|c: char| !(c.is_ascii_alphanumeric() || c == '-'))
        .filter(|w| w.starts_with("--") && w.len() > 2)
        .map(str::to_string)
        .collect()
}

/// The heading of a command's reference page, `docs/commands/NAME.md`: its first line,
/// `` # `COMMAND ...` ``.
fn reference_heading(command: &str) -> String {
    let name = command.strip_prefix("hil-daemon ").unwrap_or(command);
    let path = format!("{}/../docs/commands/{name}.md", env!("CARGO_MANIFEST_DIR"));
    let page = std::fs::read_to_string(&path)
        .unwrap_or_else(|e| panic!("{command} has no reference page {path}: {e}"));
    let heading = page.lines().next().unwrap_or_default().to_owned();
    let start = format!("# `{command}");
    assert!(
        heading
            .strip_prefix(start.as_str())
            .is_some_and(|rest| rest.starts_with([' ', '`'])),
        "{path} does not begin with a `{start} ...` heading: {heading}"
    );
    heading
}

/// Each command's reference page (`docs/commands/`) has a heading that names every flag its
/// `--help` has, and no flag it does not; its long help names the page; the README stays a
/// user's guide of at most 400 lines that names each page; every config file is named in
/// `configs/README.md`.
#[test]
fn every_command_flag_and_config_is_in_its_reference() {
    let root = concat!(env!("CARGO_MANIFEST_DIR"), "/..");
    let readme = std::fs::read_to_string(format!("{root}/README.md")).unwrap();
    assert!(
        readme.lines().count() <= 400,
        "README.md has {} lines: the reference belongs in docs/",
        readme.lines().count()
    );
    let top = help("hil-daemon", &[]);
    let commands: Vec<&str> = top
        .lines()
        .skip_while(|l| !l.starts_with("Commands:"))
        .skip(1)
        .take_while(|l| l.starts_with("  "))
        .filter_map(|l| l.split_whitespace().next())
        .filter(|c| *c != "help")
        .collect();
    assert!(commands.len() >= 9, "{top}");
    let mut checked: Vec<(String, String)> = commands
        .iter()
        .map(|c| (format!("hil-daemon {c}"), help("hil-daemon", &[c])))
        .collect();
    checked.push(("plant-emulator".into(), help("plant-emulator", &[])));
    for (command, text) in &checked {
        let heading = reference_heading(command);
        let (documented, offered) = (heading_flags(&heading), help_flags(text));
        assert!(!offered.is_empty(), "{command}: no flags in\n{text}");
        for flag in &offered {
            assert!(
                documented.contains(flag),
                "the reference heading of `{command}` lacks {flag}: {heading}"
            );
        }
        for flag in &documented {
            assert!(
                offered.contains(flag),
                "the reference heading of `{command}` names {flag}, which it does not take"
            );
        }
        let page = format!(
            "docs/commands/{}.md",
            command.strip_prefix("hil-daemon ").unwrap_or(command)
        );
        assert!(
            text.contains(&page),
            "`{command} --help` does not name {page}"
        );
        assert!(readme.contains(&page), "README.md does not name {page}");
    }
    let configs_readme = std::fs::read_to_string(format!("{root}/configs/README.md")).unwrap();
    for entry in std::fs::read_dir(format!("{root}/configs")).unwrap() {
        let name = entry.unwrap().file_name().into_string().unwrap();
        if name.ends_with(".toml") {
            assert!(
                configs_readme.contains(&format!("configs/{name}"))
                    || configs_readme.contains(&format!("`{name}`")),
                "configs/README.md does not name configs/{name}"
            );
        }
    }
}
