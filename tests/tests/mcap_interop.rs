//! The MCAP files both binaries write, read by the readers people use: the Python `mcap`
//! reader with every message validated against its channel's JSON Schema (`jsonschema`),
//! and Foxglove's TypeScript reader (`@mcap/core` with `@mcap/support`), complete files,
//! rotated segments and files cut short. `tests/run.sh` installs both readers.
#![allow(clippy::unwrap_used)] // test code: a panic is the failure report

use std::path::{Path, PathBuf};
use std::process::Command;

use hil_tests::{Scratch, config_with, daemon_run, json_ok, repo_config};
use serde_json::Value;

const INTEROP: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/interop");

/// One JSON line per file from a checker script.
fn checker(program: &str, script: &str, files: &[PathBuf]) -> Vec<Value> {
    let out = Command::new(program)
        .arg(Path::new(INTEROP).join(script))
        .args(files)
        .current_dir(INTEROP)
        .output()
        .unwrap_or_else(|e| panic!("cannot run {program} (tests/run.sh installs it): {e}"));
    assert!(
        out.status.success(),
        "{program} {script} failed (tests/run.sh installs what it needs: python3 -m pip install mcap jsonschema; npm ci --prefix tests/interop): {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

fn run(dir: &Path, name: &str, extra_config: &str) -> Value {
    let sub = dir.join(name);
    std::fs::create_dir_all(&sub).unwrap();
    let config = config_with(&sub, "paper-exp2.toml", extra_config);
    let mcap = dir.join(format!("{name}.mcap"));
    json_ok(&daemon_run(
        &config,
        &mcap,
        &["--pace", "lockstep", "--duration", "2"],
    ))
}

#[test]
fn every_file_the_binaries_write_reads_in_python_and_foxglove() {
    let dir = Scratch::new("mcap-interop");
    // Two SYNCs whose TPDOs the drive drops: cycles without feedback, whose timing record
    // has no time to feedback (`null`), must meet their schema too.
    let whole = run(
        &dir,
        "whole",
        "[emulator.faults]\ndrop_burst_start = 500\ndrop_burst_len = 2",
    );
    assert_eq!(whole["missed_feedback"], 2, "{whole}");
    let split = run(&dir, "split", "[logging]\nmax_file_mb = 0.3");
    let mut files: Vec<PathBuf> = Vec::new();
    for v in [&whole, &split] {
        for key in ["mcap_files", "emulator_mcap_files"] {
            files.extend(
                v[key]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|p| PathBuf::from(p.as_str().unwrap())),
            );
        }
    }
    assert!(files.len() >= 4, "{files:?}");
    // Cut short, as a crash leaves them: at 60 % (whole chunks before the cut) and
    // mid-way through the first chunk.
    for (name, fraction) in [("cut60", 0.6), ("cut5", 0.05)] {
        for src in ["whole.mcap", "whole-emulator.mcap"] {
            let bytes = std::fs::read(dir.join(src)).unwrap();
            let cut = dir.join(format!("{name}-{src}"));
            std::fs::write(&cut, &bytes[..(bytes.len() as f64 * fraction) as usize]).unwrap();
            files.push(cut);
        }
    }
    let ours: Vec<hil_log::ReadBack> = files
        .iter()
        .map(|f| hil_log::read_messages(&std::fs::read(f).unwrap()).unwrap())
        .collect();
    // Those two cycles are in the log, with `null` where nothing was measured (a lockstep
    // cycle waits for no deadline: no wake-up latency in any of them).
    assert!(files[0].ends_with("whole.mcap"), "{files:?}");
    let timing: Vec<Value> = ours[0]
        .messages
        .iter()
        .filter(|m| m.0 == "/loop/timing")
        .map(|m| serde_json::from_str(&m.2).unwrap())
        .collect();
    assert_eq!(
        timing
            .iter()
            .filter(|t| t["sync_to_feedback_us"].is_null() && t["compute_us"].is_null())
            .count(),
        2
    );
    assert!(timing.iter().all(|t| t["wake_latency_us"].is_null()));
    let python = checker("python3", "mcap_check.py", &files);
    let node = checker("node", "mcap_check.mjs", &files);
    assert_eq!(python.len(), files.len());
    assert_eq!(node.len(), files.len());
    for (((f, back), py), js) in files.iter().zip(&ours).zip(&python).zip(&node) {
        let name = f.display();
        let n = back.messages.len() as u64;
        eprintln!("{name}: {n} messages (truncated: {})", back.truncated);
        for (who, v) in [("python mcap", py), ("@mcap/core", js)] {
            assert_eq!(v["truncated"], back.truncated, "{who} on {name}: {v}");
            if back.truncated {
                // Up to the last whole chunk (ours also decodes what a torn chunk's
                // compressed stream gives before the cut).
                assert!(v["messages"].as_u64().unwrap() <= n, "{who} on {name}: {v}");
                assert_eq!(v["messages"], py["messages"], "the readers agree on {name}");
                assert!(v["indexed_messages"].is_null());
            } else {
                assert_eq!(v["messages"], n, "{who} on {name}: {v}");
                // The summary and indexes, as Foxglove opens a file.
                assert_eq!(v["indexed_messages"], n, "{who} indexed on {name}: {v}");
            }
        }
        // Stable, dotted schema names; log lines on Foxglove's own schema.
        for (topic, schema) in py["topics"].as_object().unwrap() {
            let schema = schema.as_str().unwrap();
            assert!(
                schema.starts_with("hil_can.") || schema.starts_with("foxglove."),
                "{name}: {topic}: {schema}"
            );
            assert!(!schema.contains('<') && !schema.contains('\''), "{schema}");
            if topic == "/log" {
                assert_eq!(schema, "foxglove.Log");
            }
        }
    }
    // The cut files still hold messages up to the cut (at 60 %), and say they were cut.
    let cut = files
        .iter()
        .position(|f| f.ends_with("cut60-whole.mcap"))
        .unwrap();
    assert!(ours[cut].truncated && !ours[cut].messages.is_empty());
    assert!(
        python[cut]["messages"].as_u64().unwrap() > 0,
        "{}",
        python[cut]
    );
}

/// Whether the JSON Schema `node` (within `root`, for `$ref`s) has the property path
/// `path`.
fn has_path(root: &Value, node: &Value, path: &[&str]) -> bool {
    if let Some(r) = node.get("$ref").and_then(Value::as_str) {
        let name = r.rsplit('/').next().unwrap();
        return has_path(root, &root["$defs"][name], path);
    }
    let Some((first, rest)) = path.split_first() else {
        return true;
    };
    if let Some(p) = node.get("properties").and_then(|p| p.get(*first)) {
        return has_path(root, p, rest);
    }
    ["anyOf", "oneOf", "allOf"].iter().any(|k| {
        node.get(*k)
            .and_then(Value::as_array)
            .is_some_and(|alts| alts.iter().any(|a| has_path(root, a, path)))
    })
}

/// The Foxglove layout in docs/ plots fields the binaries write: every topic is a
/// channel of theirs and every field path is in that channel's JSON Schema.
#[test]
fn the_foxglove_layout_plots_what_the_logs_hold() {
    let layout: Value = serde_json::from_str(
        &std::fs::read_to_string(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../docs/foxglove-layout.json"
        ))
        .unwrap(),
    )
    .unwrap();
    let channels: Vec<hil_log::Channel> = hil_daemon::log::channels()
        .into_iter()
        .chain(plant_emulator::record::channels())
        .collect();
    let schema = |topic: &str| {
        &channels
            .iter()
            .find(|c| c.topic == topic)
            .unwrap_or_else(|| panic!("the layout's topic {topic} is no channel of ours"))
            .schema
    };
    let mut plotted = 0;
    for (id, panel) in layout["configById"].as_object().unwrap() {
        for path in panel["paths"].as_array().into_iter().flatten() {
            let value = path["value"].as_str().unwrap();
            let (topic, fields) = value.split_once('.').unwrap();
            let s = schema(topic);
            let fields: Vec<&str> = fields.split('.').collect();
            assert!(
                has_path(s, s, &fields),
                "{id}: {value} is not in {topic}'s schema"
            );
            plotted += 1;
        }
        for key in ["topicPath", "topicToRender"] {
            if let Some(topic) = panel[key].as_str() {
                schema(topic);
            }
        }
    }
    assert!(plotted >= 10, "{plotted} plotted fields");
    // The walk itself: a field that does not exist is caught.
    let s = schema("/plant/sync");
    assert!(!has_path(s, s, &["truth", "no_such_field"]));
    assert!(has_path(s, s, &["truth", "side_code"]));
}

/// The bring-up's SDO exchange is in the daemon's log at the time it happened: before
/// "drive enabled in CST" and before the first cycle, not stamped when the cycle thread
/// first read its socket.
#[test]
fn the_bring_up_is_logged_when_it_happened() {
    let dir = Scratch::new("mcap-bring-up");
    json_ok(&daemon_run(
        Path::new(&repo_config("paper-exp2.toml")),
        &dir.join("b.mcap"),
        &["--pace", "asap", "--duration", "0.2"],
    ));
    let back = hil_log::read_messages(&std::fs::read(dir.join("b.mcap")).unwrap()).unwrap();
    let time_of = |topic: &str, needle: &str| {
        back.messages
            .iter()
            .filter(|m| m.0 == topic && m.2.contains(needle))
            .map(|m| m.1)
            .min()
            .unwrap_or_else(|| panic!("no {topic} message with {needle}"))
    };
    let enabled = time_of("/log", "drive enabled in CST");
    let first_cycle = time_of("/control/cycle", "\"cycle\":0,");
    let sdo: Vec<u64> = back
        .messages
        .iter()
        .filter(|m| m.0 == "/daemon/can/rx" && m.2.contains("\"function\":\"SDO_"))
        .map(|m| m.1)
        .collect();
    // Reads and writes of the plan, each answered.
    assert!(sdo.len() > 50, "{} SDO frames", sdo.len());
    assert!(
        sdo.iter().all(|&t| t < enabled),
        "every SDO frame before the enable"
    );
    assert!(enabled < first_cycle);
    // Spread over the bring-up, not all at one instant.
    let span = sdo.iter().max().unwrap() - sdo.iter().min().unwrap();
    assert!(span > 100_000, "SDO frames over {span} ns");
}
