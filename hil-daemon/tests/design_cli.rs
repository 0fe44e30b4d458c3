//! `hil-daemon design` end to end on the shipped configs.
#![allow(clippy::unwrap_used)] // test code: a panic is the failure report

use std::path::PathBuf;
use std::process::Command;

use serde_json::Value;

fn config(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../configs")
        .join(name)
}

fn design(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_hil-daemon"))
        .arg("design")
        .args(args)
        .output()
        .expect("run hil-daemon");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn json(args: &[&str]) -> Value {
    let (ok, out, err) = design(args);
    assert!(ok, "{err}");
    serde_json::from_str(&out).expect("one JSON object")
}

fn row<'a>(v: &'a Value, p: &str) -> &'a Value {
    v["stability"]
        .as_array()
        .unwrap()
        .iter()
        .find(|r| r["partition"] == p)
        .unwrap()
}

#[test]
fn experiment_1_prints_eq_27_and_its_verdicts() {
    let cfg = config("paper-exp1.toml");
    let v = json(&["--config", cfg.to_str().unwrap(), "--json"]);
    assert_eq!(v["partition"], "BM-high");
    assert!((v["gains"]["kp"].as_f64().unwrap() - 11.54).abs() < 0.01);
    assert!((v["gains"]["kv"].as_f64().unwrap() - 1.55).abs() < 0.01);
    assert_eq!(row(&v, "BM-low")["paper_26_holds"], false);
    assert_eq!(row(&v, "CM-low")["paper_26_holds"], false);
    let (ok, table, _) = design(&["--config", cfg.to_str().unwrap()]);
    assert!(
        ok && table.contains("K_P = 11.5373") && table.contains("BM-low"),
        "{table}"
    );
}

#[test]
fn experiment_2_prints_eq_28_and_flags_the_disagreement() {
    let cfg = config("paper-exp2.toml");
    let v = json(&["--config", cfg.to_str().unwrap(), "--json"]);
    assert_eq!(v["partition"], "CM-low");
    assert!((v["gains"]["kv"].as_f64().unwrap() - 19.98).abs() < 0.01);
    for p in ["BM-low", "BM-high", "CM-low", "CM-high"] {
        assert_eq!(row(&v, p)["paper_26_holds"], true, "{p}");
    }
    assert_eq!(row(&v, "BM-low")["disagrees_with_paper_26"], true);
    assert_eq!(row(&v, "BM-high")["discrete_stable"], false);
}

#[test]
fn partition_and_discrete_flags() {
    let cfg = config("paper-exp2.toml");
    let v = json(&[
        "--config",
        cfg.to_str().unwrap(),
        "--partition",
        "BM-high",
        "--discrete",
        "--json",
    ]);
    assert_eq!(v["partition"], "BM-high");
    assert_eq!(v["kind"], "discrete");
    assert_eq!(v["P"].as_array().unwrap().len(), 4);
    assert!(v["gains"]["ku"].is_f64());
}

#[test]
fn robust_gains_are_stable_in_every_partition_at_1_khz() {
    let cfg = config("robust-1khz.toml");
    let v = json(&["--config", cfg.to_str().unwrap(), "--json"]);
    for r in v["stability"].as_array().unwrap() {
        assert_eq!(r["discrete_stable"], true, "{r}");
    }
}

#[test]
fn bad_input_is_a_clear_error() {
    let (ok, _, err) = design(&["--config", "/nonexistent/x.toml"]);
    assert!(!ok && err.contains("/nonexistent/x.toml"), "{err}");
    let cfg = config("paper-exp1.toml");
    let (ok, _, err) = design(&["--config", cfg.to_str().unwrap(), "--partition", "XM-low"]);
    assert!(!ok && err.contains("XM-low"), "{err}");
    let (ok, _, err) = design(&["--config", cfg.to_str().unwrap(), "--frobnicate"]);
    assert!(!ok && err.contains("--frobnicate"), "{err}");
    let dir = std::env::temp_dir().join(format!("hil-design-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let bad = dir.join("bad.toml");
    std::fs::write(
        &bad,
        "[cycle]\nperiod_us = 1000\n[controller]\ndesign = \"CM-low\"\nbogus = 1\n",
    )
    .unwrap();
    let (ok, _, err) = design(&["--config", bad.to_str().unwrap()]);
    assert!(!ok && err.contains("bogus"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}
