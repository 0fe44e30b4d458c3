//! `--pace lockstep`: the embedded drive on the cycle thread gives the same run as the
//! threaded `asap` pace, record for record: every `/control/cycle` record of the daemon and
//! every `/plant/sync` and `/plant/event` record of the drive, for the paper's two
//! experiments and the robust gains.
#![allow(clippy::unwrap_used)] // test code: a panic is the failure report

use std::path::Path;
use std::process::Command;

use hil_log::read_messages;
use hil_tests::{bin_path, scratch_dir};
use serde_json::Value;

use hil_tests::repo_config as config;

/// The records of `topics` in `mcap`, in order, as logged (JSON).
fn records(mcap: &Path, topics: &[&str]) -> Vec<(String, String)> {
    let back = read_messages(&std::fs::read(mcap).unwrap()).unwrap();
    assert!(!back.truncated, "{} is complete", mcap.display());
    back.messages
        .into_iter()
        .filter(|(t, _, _)| topics.contains(&t.as_str()))
        .map(|(t, _, j)| (t, j))
        .collect()
}

fn run(config: &str, pace: &str, seconds: &str, mcap: &Path) -> Value {
    let out = Command::new(bin_path("hil-daemon"))
        .args([
            "run",
            "--config",
            config,
            "--pace",
            pace,
            "--duration",
            seconds,
            "--json",
            "--overwrite",
            "--mcap",
        ])
        .arg(mcap)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{pace}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn lockstep_runs_equal_threaded_asap_runs_record_for_record() {
    let dir = scratch_dir("lockstep");
    for name in ["paper-exp1.toml", "paper-exp2.toml", "robust-1khz.toml"] {
        let (a, l) = (dir.join("asap.mcap"), dir.join("lockstep.mcap"));
        let ra = run(&config(name), "asap", "5", &a);
        let rl = run(&config(name), "lockstep", "5", &l);
        for r in [&ra, &rl] {
            assert_eq!(r["stop_cause"], "duration", "{name}: {r}");
            assert_eq!(r["cycles"], 5000);
            assert_eq!(r["stop_confirmed"], true);
        }
        let daemon = |p: &Path| records(p, &["/control/cycle"]);
        let truth = |p: &Path| {
            let e = p.with_file_name(format!(
                "{}-emulator.mcap",
                p.file_stem().unwrap().to_string_lossy()
            ));
            records(&e, &["/plant/sync", "/plant/event"])
        };
        let (da, dl) = (daemon(&a), daemon(&l));
        assert_eq!(da.len(), 5000, "{name}");
        assert!(da == dl, "{name}: /control/cycle differs");
        let (ta, tl) = (truth(&a), truth(&l));
        assert!(ta.len() >= 5000, "{name}: {} plant records", ta.len());
        assert!(ta == tl, "{name}: plant truth differs");
        eprintln!(
            "{name}: {} cycle and {} plant records identical; loop wall {:.3} s asap, {:.3} s lockstep",
            da.len(),
            ta.len(),
            ra["loop_wall_s"].as_f64().unwrap(),
            rl["loop_wall_s"].as_f64().unwrap()
        );
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_long_lockstep_run_loses_no_record() {
    // Lockstep outruns the MCAP writer: its records wait for it (60 s once dropped 30134).
    let dir = scratch_dir("lockstep-long");
    let mcap = dir.join("long.mcap");
    let r = run(&config("paper-exp1.toml"), "lockstep", "60", &mcap);
    assert_eq!(r["mcap_dropped"], 0, "{r}");
    assert_eq!(records(&mcap, &["/control/cycle"]).len(), 60_000);
    let truth = records(&dir.join("long-emulator.mcap"), &["/plant/sync"]);
    assert!(truth.len() >= 60_000, "{}", truth.len());
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A 1 s run of experiment 1 in `pace` with `extra` config (a small log channel): it ends
/// by its duration with no record dropped, every cycle record and the drive's truth kept.
fn loses_nothing(tag: &str, pace: &str, extra: &str) {
    let dir = scratch_dir(tag);
    let cfg = hil_tests::config_with(&dir, "paper-exp1.toml", extra);
    let mcap = dir.join("run.mcap");
    let r = run(cfg.to_str().unwrap(), pace, "1", &mcap);
    assert_eq!(r["stop_cause"], "duration", "{r}");
    assert_eq!(r["mcap_dropped"], 0, "{r}");
    assert_eq!(records(&mcap, &["/control/cycle"]).len(), 1000);
    let truth = records(&dir.join("run-emulator.mcap"), &["/plant/sync"]);
    assert!(truth.len() >= 1000, "{}", truth.len());
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Every producer of a lockstep run's log waits for the writer, not only the cycle thread:
/// with a channel of 4 records the cycle thread keeps it full, and the tokio side's records
/// (the bring-up's frames, the log lines) found no room (16 dropped in a 3 s run before).
/// The heartbeats are widened: such a run is slower than real time, and the drive beats in
/// virtual time while the daemon supervises it in wall time.
#[test]
fn a_lockstep_run_with_a_tiny_log_channel_loses_nothing() {
    loses_nothing(
        "lockstep-tiny-channel",
        "lockstep",
        "[logging]\nchannel_capacity = 4\n\n[limits]\ndrive_heartbeat_ms = 60000\nmaster_heartbeat_ms = 60000\n",
    );
}

/// An `asap` run is virtual time too: its producers wait for a writer that falls behind
/// rather than drop (a 60 s asap run of experiment 1 on a loaded host once dropped 141 804
/// records). A 64-record channel holds 6 ms of a 1 kHz loop's records and the writer takes
/// them every 10 ms: every asap cycle outruns it.
#[test]
fn an_asap_run_that_outruns_its_writer_loses_nothing() {
    loses_nothing(
        "asap-small-channel",
        "asap",
        "[logging]\nchannel_capacity = 64\n",
    );
}
