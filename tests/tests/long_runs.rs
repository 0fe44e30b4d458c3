//! Long runs: logs that rotate into segments, a log that cannot be written as a fault of
//! its own, and memory that does not grow with the run. Each runs the `hil-daemon` binary
//! with the embedded emulated drive.
#![allow(clippy::unwrap_used)] // test code: a panic is the failure report

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use hil_tests::{Scratch, bin_path, daemon_run, hil_daemon, json_of as report, json_ok};
use serde_json::Value;

/// `configs/paper-exp2.toml` with `extra` appended (it has no `[logging]` of its own).
fn config_with(dir: &Path, extra: &str) -> PathBuf {
    hil_tests::config_with(dir, "paper-exp2.toml", extra)
}

/// `hil-daemon run --json --config CONFIG --mcap MCAP ARGS...`, not started yet.
fn daemon(config: &Path, mcap: &Path, args: &[&str]) -> Command {
    let mut c = Command::new(bin_path("hil-daemon"));
    c.arg("run")
        .arg("--json")
        .arg("--config")
        .arg(config)
        .arg("--mcap")
        .arg(mcap)
        .args(args);
    c
}

/// Messages per topic, `/log` left out (its lines are not the same from run to run).
fn topic_counts(back: &hil_log::ReadBack) -> BTreeMap<String, usize> {
    let mut counts = BTreeMap::new();
    for (topic, _, _) in &back.messages {
        if topic != "/log" {
            *counts.entry(topic.clone()).or_default() += 1;
        }
    }
    counts
}

fn files(v: &Value, key: &str) -> Vec<PathBuf> {
    v[key]
        .as_array()
        .unwrap_or_else(|| panic!("{key} in {v}"))
        .iter()
        .map(|p| PathBuf::from(p.as_str().expect("a path")))
        .collect()
}

/// Rotated by size, a lockstep run's two logs are several complete segments each, whose
/// messages add up to the unsplit run's, topic by topic; `analyze` takes the segments as
/// one run and finds what it finds in the unsplit one.
#[test]
fn rotated_logs_add_up_to_the_unsplit_run() {
    let dir = Scratch::new("long-rotate-size");
    let args = ["--pace", "lockstep", "--duration", "20"];
    let whole_cfg = config_with(&dir, "");
    let whole = daemon_run(&whole_cfg, &dir.join("whole.mcap"), &args);
    assert!(whole.status.success(), "{}", report(&whole));
    let split_cfg = config_with(&dir, "[logging]\nmax_file_mb = 0.25");
    let split = daemon_run(&split_cfg, &dir.join("split.mcap"), &args);
    let v = report(&split);
    assert!(split.status.success(), "{v}");
    assert!(
        !dir.join("split.mcap").exists(),
        "a rotated log is only segments"
    );
    for (key, base) in [
        ("mcap_files", "split"),
        ("emulator_mcap_files", "split-emulator"),
    ] {
        let segments = files(&v, key);
        assert!(segments.len() >= 3, "{key}: {segments:?}");
        assert_eq!(
            segments,
            hil_log::segments_of(&dir.join(format!("{base}.mcap")))
        );
        for (n, f) in segments.iter().enumerate() {
            assert_eq!(
                *f,
                hil_log::segment_path(&dir.join(format!("{base}.mcap")), n as u32)
            );
            let back = hil_log::read_messages(&std::fs::read(f).unwrap()).unwrap();
            assert!(!back.truncated, "{} complete", f.display());
            assert!(
                back.metadata.iter().any(|m| m.0 == "config"),
                "{}",
                f.display()
            );
            if n + 1 < segments.len() {
                // A segment passes 0.25 MB by at most one chunk.
                let len = std::fs::metadata(f).unwrap().len();
                assert!(
                    (250_000..250_000 + 256 * 1024).contains(&len),
                    "{} {len} B",
                    f.display()
                );
            }
        }
    }
    // Nothing lost at a rotation: the segments hold every message the writer wrote.
    let parts = hil_log::read_log(&dir.join("split.mcap")).unwrap();
    assert_eq!(
        parts.messages.len() as u64,
        v["mcap_messages"].as_u64().unwrap()
    );
    for base in ["", "-emulator"] {
        let one = hil_log::read_log(&dir.join(format!("whole{base}.mcap"))).unwrap();
        let parts = hil_log::read_log(&dir.join(format!("split{base}.mcap"))).unwrap();
        let (a, b) = (topic_counts(&one), topic_counts(&parts));
        assert_eq!(
            a.keys().collect::<Vec<_>>(),
            b.keys().collect::<Vec<_>>(),
            "{base}"
        );
        // In lockstep the cycle's and the plant's records are the same, not only as many
        // (the frames of the bring-up, in wall time, differ by a heartbeat or two).
        let of = |back: &hil_log::ReadBack| -> Vec<(String, String)> {
            back.messages
                .iter()
                .filter(|m| {
                    [
                        "/control/cycle",
                        "/plant/sync",
                        "/plant/event",
                        "/drive/event",
                    ]
                    .contains(&m.0.as_str())
                })
                .map(|m| (m.0.clone(), m.2.clone()))
                .collect()
        };
        assert_eq!(of(&parts), of(&one), "{base}");
        // Every other record is as many in both runs. The frame topics are not: the
        // tokio side's heartbeats go out in wall time all through a lockstep run, and how
        // many a run sees depends on how long it took (11 apart in a loaded CI run).
        for (topic, n) in a.iter().filter(|(t, _)| !t.contains("/can/")) {
            assert_eq!(*n, b[topic], "{base} {topic}");
        }
    }
    // `hil-daemon COMMAND NAME.mcap NAME-emulator.mcap EXTRA... --json`, which must succeed.
    let both = |command: &str, name: &str, extra: &[&std::ffi::OsStr]| -> Value {
        let (run, emu) = (
            dir.join(format!("{name}.mcap")),
            dir.join(format!("{name}-emulator.mcap")),
        );
        let mut args = vec![command.as_ref(), run.as_os_str(), emu.as_os_str()];
        args.extend_from_slice(extra);
        args.push("--json".as_ref());
        json_ok(&hil_daemon(&args))
    };
    let analyze = |name: &str| both("analyze", name, &[]);
    let (a, b) = (analyze("whole"), analyze("split"));
    for key in [
        "class",
        "final_error_rad",
        "settling_time_s",
        "partitions",
        "limit_cycle",
        "cycles",
        "stop_cause",
    ] {
        assert_eq!(a[key], b[key], "{key}: {a} vs {b}");
    }
    // `export` reads the segments one after the other as one log: the same rows as the
    // unsplit run's, the loop timing included (a lockstep run's bus is on its own
    // timeline), but for the log times.
    let export = |name: &str| -> PathBuf {
        let csv = dir.join(format!("{name}-csv"));
        both("export", name, &["--csv".as_ref(), csv.as_os_str()]);
        csv
    };
    let (a, b) = (export("whole"), export("split"));
    let rows = |csv: &Path, file: &str, skip: &[&str]| -> Vec<Vec<String>> {
        let mut r = csv::Reader::from_path(csv.join(file)).unwrap();
        let header: Vec<String> = r.headers().unwrap().iter().map(str::to_owned).collect();
        r.records()
            .map(|rec| {
                let rec = rec.unwrap();
                header
                    .iter()
                    .zip(rec.iter())
                    .filter(|(h, _)| !skip.contains(&h.as_str()))
                    .map(|(_, v)| v.to_owned())
                    .collect()
            })
            .collect()
    };
    let cycles = rows(&a, "cycles.csv", &["log_time_ns"]);
    assert_eq!(cycles.len(), 20_000);
    assert_eq!(cycles, rows(&b, "cycles.csv", &["log_time_ns"]));
    for file in ["plant.csv", "plant_events.csv"] {
        let whole = rows(&a, file, &["log_time_ns"]);
        assert!(!whole.is_empty(), "{file}");
        assert_eq!(whole, rows(&b, file, &["log_time_ns"]), "{file}");
    }
}

/// Rotated by time in real time, each segment spans at most `max_file_s` of log time, and
/// `keep_last` bounds how many stay on disk.
#[test]
fn a_log_rotated_by_time_keeps_the_last_segments() {
    let dir = Scratch::new("long-rotate-time");
    // Slack for a debug build on a shared machine: what is tested is the logs, not the
    // deadlines.
    let cfg = config_with(
        &dir,
        "[logging]\nmax_file_s = 0.5\nkeep_last = 3\n[limits]\nmax_missed_feedback = 1000000",
    );
    let out = daemon_run(
        &cfg,
        &dir.join("t.mcap"),
        &["--pace", "realtime", "--duration", "3"],
    );
    let v = report(&out);
    assert!(out.status.success(), "{v}");
    let kept = files(&v, "mcap_files");
    assert_eq!(kept.len(), 3, "{kept:?}");
    assert_eq!(kept, hil_log::segments_of(&dir.join("t.mcap")));
    // Over 3 s at 0.5 s a segment, at least six were written: the oldest are gone.
    let first = kept[0].file_name().unwrap().to_string_lossy().into_owned();
    let n: u32 = first["t.".len()..first.len() - ".mcap".len()]
        .parse()
        .unwrap();
    assert!(n >= 3, "{first}");
    assert!(!hil_log::segment_path(&dir.join("t.mcap"), 0).exists());
    for f in &kept {
        let back = hil_log::read_messages(&std::fs::read(f).unwrap()).unwrap();
        assert!(!back.truncated);
        let times: Vec<u64> = back.messages.iter().map(|m| m.1).collect();
        let span = times.iter().max().unwrap() - times.iter().min().unwrap();
        assert!(span < 500_000_000, "{}: {span} ns", f.display());
    }
}

/// The daemon with a file size limit on its process (`ulimit -f`): its logs' writes fail
/// (EFBIG) once a file reaches `bytes`, as on a full disk.
fn with_file_size_limit(mut c: Command, bytes: u64) -> Output {
    use std::os::unix::process::CommandExt;
    // SAFETY: setrlimit is async-signal-safe; nothing else runs between fork and exec.
    unsafe {
        c.pre_exec(move || {
            let lim = libc::rlimit {
                rlim_cur: bytes,
                rlim_max: bytes,
            };
            if libc::setrlimit(libc::RLIMIT_FSIZE, &lim) == 0 {
                Ok(())
            } else {
                Err(std::io::Error::last_os_error())
            }
        });
    }
    c.output().unwrap()
}

/// A log that cannot be written stops the run with `log_failed` through the safe stop;
/// the report is printed all the same, with the error, and the log holds what was
/// written before it. With `logging.on_error = "continue"` the run goes on to its end and
/// counts what was lost.
#[test]
fn a_log_that_cannot_be_written_is_a_fault() {
    let dir = Scratch::new("long-log-fails");
    let cfg = config_with(&dir, "");
    let mcap = dir.join("full.mcap");
    let out = with_file_size_limit(
        daemon(&cfg, &mcap, &["--pace", "asap", "--duration", "600"]),
        300_000,
    );
    let v = report(&out);
    assert_eq!(out.status.code(), Some(1), "{v}");
    hil_tests::assert_stop(&v, "log_failed");
    assert_eq!(v["stop_confirmed"], true, "the safe stop went through: {v}");
    let e = v["log_error"].as_str().expect("the error in the report");
    assert!(e.contains("full") && e.contains("File too large"), "{e}");
    // Seen within a few cycles of the first failed write, not at the end of 600 s.
    assert!(v["cycles"].as_u64().unwrap() < 600_000, "{v}");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("stopping (logging.on_error = \"stop\")"),
        "{stderr}"
    );
    // Whichever log hit the limit first, both read back up to where they end.
    for f in [&mcap, &dir.join("full-emulator.mcap")] {
        let back = hil_log::read_messages(&std::fs::read(f).unwrap()).unwrap();
        assert!(!back.messages.is_empty(), "{}", f.display());
    }

    let cfg = config_with(&dir, "[logging]\non_error = \"continue\"");
    let mcap = dir.join("cont.mcap");
    let out = with_file_size_limit(
        daemon(&cfg, &mcap, &["--pace", "asap", "--duration", "20"]),
        300_000,
    );
    let v = report(&out);
    hil_tests::assert_stop(&v, "duration");
    assert_eq!(v["cycles"], 20_000, "{v}");
    assert!(
        v["log_error"]
            .as_str()
            .is_some_and(|e| e.contains("File too large")),
        "{v}"
    );
    assert!(v["mcap_lost"].as_u64().unwrap() > 1000, "{v}");
    assert!(String::from_utf8_lossy(&out.stderr).contains("the run goes on without that log"));
}

/// The heap after 10 s and after 300 s of an asap run, rotating its logs, is the same
/// within 1 MB: nothing in the daemon grows with the run (timing statistics stream, each
/// segment's chunk index is dropped with it).
#[test]
fn memory_does_not_grow_with_the_run() {
    let dir = Scratch::new("long-heap");
    let cfg = config_with(&dir, "[logging]\nmax_file_mb = 2\nkeep_last = 2");
    let peak = |seconds: &str| -> u64 {
        let out = daemon_run(
            &cfg,
            &dir.join(format!("{seconds}.mcap")),
            &["--pace", "asap", "--duration", seconds],
        );
        let v = report(&out);
        hil_tests::assert_stop(&v, "duration");
        v["heap_peak_bytes"].as_u64().unwrap()
    };
    let (short, long) = (peak("10"), peak("300"));
    eprintln!("heap peak {short} B after 10 s, {long} B after 300 s");
    assert!(
        long.abs_diff(short) < 1_000_000,
        "heap peak {short} B after 10 s, {long} B after 300 s"
    );
}
