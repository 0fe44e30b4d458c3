//! `hil-daemon sweep`: a 3x3 grid of experiment 2's gains gives, point for point, the class
//! and the figures that a plain `hil-daemon run` of that point's config and `hil-daemon
//! analyze` of its MCAPs give (the sweep's runs write none: their records go to the
//! analysis as they are made); the CSV, the JSON and the map are written.
#![allow(clippy::unwrap_used)] // test code: a panic is the failure report

use std::path::Path;
use std::process::Command;

use hil_tests::{Scratch, bin_path, repo_config};
use serde_json::Value;

const SECONDS: &str = "3";

fn daemon(args: &[&str]) -> std::process::Output {
    Command::new(bin_path("hil-daemon"))
        .args(args)
        .output()
        .unwrap()
}

fn json(out: &std::process::Output) -> Value {
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "{e}: {}\n{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        )
    })
}

/// The analysis of one plain run of experiment 2 with these gains.
fn individual_analysis(dir: &Path, i: usize, gains: (f64, f64, f64, f64)) -> Value {
    let base = std::fs::read_to_string(repo_config("paper-exp2.toml")).unwrap();
    // The same file with the design replaced by the explicit gains.
    let start = base.find("[controller]").unwrap();
    let end = start + base[start..].find("\n[reference]").unwrap();
    let (kp, kv, ki, ku) = gains;
    let text = format!(
        "{}[controller.gains]\nkp = {kp:?}\nkv = {kv:?}\nki = {ki:?}\nku = {ku:?}\n{}",
        &base[..start],
        &base[end..]
    );
    let cfg = dir.join(format!("point-{i}.toml"));
    std::fs::write(&cfg, text).unwrap();
    let mcap = dir.join(format!("point-{i}.mcap"));
    let run = daemon(&[
        "run",
        "--config",
        cfg.to_str().unwrap(),
        "--pace",
        "lockstep",
        "--duration",
        SECONDS,
        "--json",
        "--mcap",
        mcap.to_str().unwrap(),
    ]);
    let report = json(&run);
    let emulator = report["emulator_mcap"].as_str().unwrap().to_owned();
    let analysis = json(&daemon(&[
        "analyze",
        mcap.to_str().unwrap(),
        &emulator,
        "--json",
    ]));
    assert_eq!(analysis["stop_cause"], report["stop_cause"]);
    analysis
}

/// Two figures agree: both absent, or equal to a few parts in 1e12 (a log's JSON is
/// parsed back to within an ulp or so; the sweep's records are not serialised).
fn agree(a: &Value, b: &Value) -> bool {
    match (a.as_f64(), b.as_f64()) {
        (Some(a), Some(b)) => (a - b).abs() <= 1e-12 * a.abs().max(1.0),
        _ => a.is_null() && b.is_null(),
    }
}

#[test]
fn a_3x3_sweep_classifies_each_point_as_its_own_run_does() {
    let dir = Scratch::new("sweep");
    let out = dir.join("out");
    let sweep = daemon(&[
        "sweep",
        "--config",
        &repo_config("paper-exp2.toml"),
        "--set",
        "controller.gains.kp=10,17.36,25",
        "--set",
        "controller.gains.kv=4,8,20",
        "--duration",
        SECONDS,
        "--jobs",
        "2",
        "--out",
        out.to_str().unwrap(),
    ]);
    let stdout = String::from_utf8_lossy(&sweep.stdout);
    assert!(
        sweep.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&sweep.stderr)
    );
    assert!(stdout.contains("9 runs"), "{stdout}");
    let doc: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("sweep.json")).unwrap()).unwrap();
    let rows = doc["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 9);
    // The gains the config designs (K_I, K_U are not swept).
    let design = json(&daemon(&[
        "design",
        "--config",
        &repo_config("paper-exp2.toml"),
        "--json",
    ]));
    let (ki, ku) = (
        design["gains"]["ki"].as_f64().unwrap(),
        design["gains"]["ku"].as_f64().unwrap(),
    );
    let mut classes = std::collections::BTreeSet::new();
    for (i, row) in rows.iter().enumerate() {
        assert_eq!(row["index"], i);
        let kp = row["keys"]["controller.gains.kp"].as_f64().unwrap();
        let kv = row["keys"]["controller.gains.kv"].as_f64().unwrap();
        let class = row["class"].as_str().unwrap();
        let own = individual_analysis(&dir, i, (kp, kv, ki, ku));
        assert_eq!(class, own["class"], "point {i}: kp {kp}, kv {kv}");
        let lc = &own["limit_cycle"];
        for (key, want) in [
            ("settling_time_s", &own["settling_time_s"]),
            ("final_error_rad", &own["final_error_rad"]),
            ("limit_cycle_amplitude_rad", &lc["amplitude_rad"]),
            ("limit_cycle_period_s", &lc["period_s"]),
        ] {
            assert!(
                agree(&row[key], want),
                "point {i} {key}: {} against {want}",
                row[key]
            );
        }
        for (p, t) in own["partitions"].as_object().unwrap() {
            assert!(
                agree(&row["partition_s"][p], &t["seconds"]),
                "point {i} {p}: {row}"
            );
        }
        assert_eq!(row["stop_cause"], "duration");
        for p in ["BM-low", "BM-high", "CM-low", "CM-high"] {
            assert!(row["rho"][p].as_f64().unwrap() > 0.0, "{row}");
        }
        let total: f64 = row["partition_s"]
            .as_object()
            .unwrap()
            .values()
            .map(|v| v.as_f64().unwrap())
            .sum();
        // The plant's own time over the run's 3 s, not the SYNCs of the safe stop after it.
        assert!(
            (total - 3.0).abs() < 1e-9,
            "time per partition adds up: {total}"
        );
        classes.insert(class.to_owned());
    }
    assert!(
        classes.len() >= 2,
        "the grid spans more than one class: {classes:?}"
    );
    let csv = std::fs::read_to_string(out.join("sweep.csv")).unwrap();
    assert_eq!(csv.lines().count(), 10, "{csv}");
    assert!(csv.starts_with("index,controller.gains.kp,controller.gains.kv,class,"));
    let png = std::fs::read(out.join("sweep.png")).unwrap();
    assert!(png.starts_with(b"\x89PNG"));
    let written: Vec<_> = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    assert!(
        written.iter().all(|f| f.starts_with("sweep.")),
        "the runs write no MCAP: {written:?}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_bad_set_is_refused_naming_it_and_nothing_runs() {
    let dir = Scratch::new("sweep-bad");
    let out = dir.join("out");
    for (set, says) in [
        ("controller.gains.kp", "KEY=LIST"),
        ("plant.no_such_key=1,2", "no_such_key"),
        ("cycle.period_us=0,1000", "period"),
    ] {
        let r = daemon(&[
            "sweep",
            "--config",
            &repo_config("paper-exp2.toml"),
            "--set",
            set,
            "--out",
            out.to_str().unwrap(),
        ]);
        let err = String::from_utf8_lossy(&r.stderr);
        assert!(!r.status.success(), "{set}");
        assert!(err.contains(says), "{set}: {err}");
        assert!(!out.exists(), "{set}: nothing written");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// Ctrl-C stops a sweep: the run in progress ends in its safe stop and no other starts.
/// Its rows say so (`interrupted`, not a class of a run cut short), the CSV and JSON hold
/// every row, there is no map, and the exit status is 130 as for `run`.
#[test]
fn sigint_stops_a_sweep_with_what_it_has() {
    use std::time::{Duration, Instant};
    let dir = Scratch::new("sweep-sigint");
    let out = dir.join("out");
    // One job, runs of 600 s: the first is still running when the signal comes.
    let child = Command::new(bin_path("hil-daemon"))
        .args(["sweep", "--config", &repo_config("paper-exp2.toml")])
        .args([
            "--set",
            "controller.gains.kp=10,20",
            "--set",
            "controller.gains.kv=10,20",
        ])
        .args(["--jobs", "1", "--duration", "600", "--keep-runs", "--out"])
        .arg(&out)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // The first run has begun when its MCAP is there.
    let first = out.join("runs").join("00000.mcap");
    let until = Instant::now() + Duration::from_secs(60);
    while !first.exists() {
        assert!(Instant::now() < until, "the first run never began");
        std::thread::sleep(Duration::from_millis(10));
    }
    // SAFETY: a signal to the child this test started and has not waited for yet.
    assert_eq!(
        unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGINT) },
        0
    );
    let done = child.wait_with_output().unwrap();
    let said = String::from_utf8_lossy(&done.stdout);
    assert_eq!(done.status.code(), Some(130), "{said}");
    assert!(
        said.contains("no map: the sweep was stopped by sigint (0 of 4 runs done)"),
        "{said}"
    );
    assert!(!out.join("sweep.png").exists());
    let rows: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("sweep.json")).unwrap()).unwrap();
    let rows = rows["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 4);
    for (i, r) in rows.iter().enumerate() {
        assert_eq!(r["class"], "interrupted", "{r}");
        let error = r["error"].as_str().unwrap();
        match i {
            // Stopped in its cycle (after its safe stop), or before its bring-up.
            0 => assert!(error.starts_with("stopped by sigint"), "{r}"),
            _ => assert_eq!(error, "not run: the sweep was stopped by sigint", "{r}"),
        }
    }
    let csv = std::fs::read_to_string(out.join("sweep.csv")).unwrap();
    assert_eq!(
        csv.lines().filter(|l| l.contains(",interrupted,")).count(),
        4
    );
}
