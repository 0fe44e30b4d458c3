//! `hil-daemon export` (a run as CSV files) and `hil-daemon recover` (a log a crash cut
//! short, rewritten whole), on runs of the binary with the embedded emulated drive.
#![allow(clippy::unwrap_used)] // test code: a panic is the failure report

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use hil_tests::{Scratch, bin_path, daemon_run, hil_daemon, json_ok, repo_config};
use serde_json::Value;

const INTEROP: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/interop");

fn counts(back: &hil_log::ReadBack) -> BTreeMap<String, usize> {
    let mut c = BTreeMap::new();
    for (t, _, _) in &back.messages {
        *c.entry(t.clone()).or_default() += 1;
    }
    c
}

/// (header, data rows) of a CSV file.
fn table(path: &Path) -> (Vec<String>, Vec<Vec<String>>) {
    let mut r = csv::Reader::from_path(path).unwrap();
    let header = r.headers().unwrap().iter().map(str::to_owned).collect();
    let rows = r
        .records()
        .map(|rec| rec.unwrap().iter().map(str::to_owned).collect())
        .collect();
    (header, rows)
}

fn export(run: &Path, emu: Option<&Path>, dir: &Path) -> (Value, String) {
    let mut args = vec![Path::new("export"), run];
    args.extend(emu);
    args.extend([Path::new("--csv"), dir, Path::new("--json")]);
    let out = hil_daemon(&args);
    (
        json_ok(&out),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn export_writes_one_row_per_record_with_si_column_names() {
    let dir = Scratch::new("export");
    json_ok(&daemon_run(
        Path::new(&repo_config("paper-exp1.toml")),
        &dir.join("r.mcap"),
        &["--pace", "lockstep", "--duration", "3"],
    ));
    // Another run just after, whose emulated drive's log is used below: in lockstep the two
    // runs' log times overlap (each spans its simulated seconds from its start) only if it
    // starts within the first one's 3 s, so before anything else is done.
    json_ok(&daemon_run(
        Path::new(&repo_config("paper-exp1.toml")),
        &dir.join("r2.mcap"),
        &["--pace", "lockstep", "--duration", "1"],
    ));
    let run = hil_log::read_log(&dir.join("r.mcap")).unwrap();
    let emu = hil_log::read_log(&dir.join("r-emulator.mcap")).unwrap();
    let (rc, ec) = (counts(&run), counts(&emu));
    let csv = dir.join("csv");
    let (v, err) = export(
        &dir.join("r.mcap"),
        Some(&dir.join("r-emulator.mcap")),
        &csv,
    );
    assert_eq!(v["truncated"], false);
    assert!(!err.contains("ends early"), "{err}");
    let (h, rows) = table(&csv.join("cycles.csv"));
    assert_eq!(
        h[..10],
        [
            "log_time_ns",
            "cycle",
            "t_s",
            "reference_rad",
            "q_m_rad",
            "qdot_m_rad_per_s",
            "error_rad",
            "integral_rad_s",
            "command_unsat_nm",
            "command_nm"
        ]
    );
    assert!(h.contains(&"wake_latency_us".to_owned()) && h.contains(&"state_code".to_owned()));
    assert_eq!(rows.len(), rc["/control/cycle"]);
    assert_eq!(rows.len(), 3000);
    // Every row has every column; numbers parse; booleans are 0/1.
    let col = |name: &str| h.iter().position(|c| c == name).unwrap();
    for r in &rows {
        assert_eq!(r.len(), h.len());
        r[col("q_m_rad")].parse::<f64>().unwrap();
        assert!(["0", "1"].contains(&r[col("feedback_ok")].as_str()));
    }
    assert_eq!(rows[1][col("t_s")], "0.001");
    let (h, rows) = table(&csv.join("plant.csv"));
    assert!(h.contains(&"q_l_rad".to_owned()) && h.contains(&"partition_code".to_owned()));
    assert_eq!(rows.len(), ec["/plant/sync"]);
    let (_, rows) = table(&csv.join("plant_events.csv"));
    assert_eq!(rows.len(), ec["/plant/event"]);
    let (h, rows) = table(&csv.join("events.csv"));
    assert_eq!(h, ["log_time_ns", "source", "kind", "json"]);
    assert_eq!(
        rows.len(),
        rc.get("/drive/state").copied().unwrap_or(0) + ec["/drive/event"]
    );
    assert!(rows.iter().any(|r| r[2] == "Transition"));
    for t in v["tables"].as_array().unwrap() {
        let (_, rows) = table(Path::new(t["path"].as_str().unwrap()));
        assert_eq!(t["rows"], rows.len());
    }

    // A log cut short: exported up to where it ends, with a warning that names recover.
    let bytes = std::fs::read(dir.join("r.mcap")).unwrap();
    std::fs::write(dir.join("cut.mcap"), &bytes[..bytes.len() * 6 / 10]).unwrap();
    let cut = hil_log::read_log(&dir.join("cut.mcap")).unwrap();
    let cut_cycles = counts(&cut)["/control/cycle"];
    assert!(cut_cycles > 0 && cut_cycles < 3000);
    let (v, err) = export(&dir.join("cut.mcap"), None, &dir.join("cut-csv"));
    assert_eq!(v["truncated"], true);
    assert!(
        err.contains("ends early") && err.contains("hil-daemon recover"),
        "{err}"
    );
    let (_, rows) = table(&dir.join("cut-csv/cycles.csv"));
    assert_eq!(rows.len(), cut_cycles);
    assert!(
        !dir.join("cut-csv/plant.csv").exists(),
        "no emulator log, no plant table"
    );

    // The emulated drive's log of the other run, made just after this one: their log times
    // overlap, so the runs' names in their metadata tell them apart. An error naming the
    // file, for export and analyze, and the export's files are as they were.
    let run_id = |back: &hil_log::ReadBack| {
        back.metadata
            .iter()
            .find(|(name, _)| name == "run")
            .map(|(_, m)| m["id"].clone())
            .unwrap()
    };
    let emu2 = hil_log::read_log(&dir.join("r2-emulator.mcap")).unwrap();
    assert_eq!(run_id(&run), run_id(&emu));
    assert_ne!(run_id(&run), run_id(&emu2));
    let cycle_times: Vec<u64> = run
        .messages
        .iter()
        .filter(|m| m.0 == "/control/cycle")
        .map(|m| m.1)
        .collect();
    let last_cycle = *cycle_times.last().unwrap();
    assert!(
        emu2.messages
            .iter()
            .any(|m| m.0 == "/plant/sync" && (cycle_times[0]..=last_cycle).contains(&m.1)),
        "the second run's SYNCs are not in the first's time: the test shows nothing"
    );
    let before = std::fs::read(csv.join("plant.csv")).unwrap();
    let (r1, e2) = (dir.join("r.mcap"), dir.join("r2-emulator.mcap"));
    for command in ["export", "analyze"] {
        let mut args = vec![Path::new(command), &r1, &e2];
        if command == "export" {
            args.extend([Path::new("--csv"), &csv]);
        }
        let out = hil_daemon(&args);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success()
                && err.contains("r2-emulator.mcap: it is the log of run")
                && err.contains("another run's log"),
            "{command}: {err}"
        );
    }
    assert_eq!(std::fs::read(csv.join("plant.csv")).unwrap(), before);

    // Not a run log (the emulator's given as the daemon's), or a missing emulator log: an
    // error naming it, and nothing written.
    for (run, emu, says) in [
        (dir.join("r-emulator.mcap"), None, "no /control/cycle"),
        (
            dir.join("r.mcap"),
            Some(dir.join("nope.mcap")),
            "nope.mcap: no such file",
        ),
    ] {
        let out_dir = dir.join("not-written");
        let mut args = vec![Path::new("export"), &run];
        args.extend(emu.as_deref());
        args.extend([Path::new("--csv"), &out_dir]);
        let out = hil_daemon(&args);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains(says), "{err}");
        assert!(!out_dir.exists(), "{err}");
    }
}

/// A run killed with SIGKILL leaves a log that Foxglove's indexed reader refuses; recover
/// rewrites it whole, and the readers people use read it, every message.
#[test]
fn a_log_cut_by_sigkill_is_recovered_for_every_reader() {
    let dir = Scratch::new("recover");
    let mcap = dir.join("killed.mcap");
    let mut child = Command::new(bin_path("hil-daemon"))
        .args([
            "run",
            "--pace",
            "asap",
            "--duration",
            "600",
            "--json",
            "--config",
        ])
        .arg(repo_config("paper-exp2.toml"))
        .arg("--mcap")
        .arg(&mcap)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // Killed once its log holds a few chunks (the writer ends one at least once a second).
    let end = Instant::now() + Duration::from_secs(60);
    while std::fs::metadata(&mcap).map_or(0, |m| m.len()) < 400_000 {
        assert!(Instant::now() < end, "the run's log never grew");
        std::thread::sleep(Duration::from_millis(20));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let killed = hil_log::read_messages(&std::fs::read(&mcap).unwrap()).unwrap();
    assert!(killed.truncated, "SIGKILL leaves no summary");
    let v = json_ok(&hil_daemon(&[
        Path::new("recover"),
        &mcap,
        Path::new("--json"),
    ]));
    let recovered = PathBuf::from(v["output"].as_str().unwrap());
    assert_eq!(recovered, dir.join("killed-recovered.mcap"));
    assert_eq!(v["input_truncated"], true);
    assert_eq!(v["messages"], killed.messages.len());
    let back = hil_log::read_messages(&std::fs::read(&recovered).unwrap()).unwrap();
    assert!(!back.truncated);
    assert_eq!(back.messages, killed.messages);
    assert!(back.metadata.iter().any(|m| m.0 == "config"));
    for (program, script) in [("python3", "mcap_check.py"), ("node", "mcap_check.mjs")] {
        let out = Command::new(program)
            .arg(Path::new(INTEROP).join(script))
            .arg(&recovered)
            .current_dir(INTEROP)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{program} (tests/run.sh installs the readers): {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let r: Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(r["truncated"], false, "{program}: {r}");
        assert_eq!(r["messages"], killed.messages.len(), "{program}: {r}");
        assert_eq!(
            r["indexed_messages"],
            killed.messages.len(),
            "{program} indexed: {r}"
        );
    }
    // Never over a file: a second recover to the same output is refused, naming it.
    let again = hil_daemon(&[Path::new("recover"), &mcap]);
    assert!(!again.status.success());
    let err = String::from_utf8_lossy(&again.stderr);
    assert!(
        err.contains("cannot write") && err.contains("killed-recovered.mcap: File exists"),
        "{err}"
    );
}
