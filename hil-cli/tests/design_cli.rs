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
    let (code, out, err) = design_status(args);
    (code == Some(0), out, err)
}

/// `hil-daemon design ARGS`: exit code, stdout, stderr.
fn design_status(args: &[&str]) -> (Option<i32>, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_hil-daemon"))
        .arg("design")
        .args(args)
        .output()
        .expect("run hil-daemon");
    (
        out.status.code(),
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

/// A matrix from the JSON's rows.
#[cfg(feature = "lmi")]
fn matrix(v: &Value) -> nalgebra::DMatrix<f64> {
    let rows: Vec<Vec<f64>> = serde_json::from_value(v.clone()).unwrap();
    nalgebra::DMatrix::from_fn(rows.len(), rows[0].len(), |i, j| rows[i][j])
}

/// The certified config's JSON is enough to check its certificate with a few lines of
/// linear algebra: for each partition, the eigenvalues of P^-1 A'PA are at most lambda^2.
#[cfg(feature = "lmi")]
#[test]
fn certify_json_carries_what_checks_the_certificate() {
    let cfg = config("certified-2khz.toml");
    let (code, out, err) =
        design_status(&["--config", cfg.to_str().unwrap(), "--certify", "--json"]);
    assert_eq!(code, Some(0), "{err}");
    let v: Value = serde_json::from_str(&out).unwrap();
    let s = &v["sampled"];
    assert_eq!(s["feasible"], true);
    let lambda = s["rate"].as_f64().unwrap();
    assert!(lambda < 1.0);
    let p = matrix(&s["P"]);
    let p_inv = p.clone().try_inverse().unwrap();
    let parts = s["partitions"].as_array().unwrap();
    assert_eq!(parts.len(), 4);
    for part in parts {
        let a = matrix(&part["closed_loop"]);
        assert_eq!(a.shape(), (4, 4));
        let m = &p_inv * a.transpose() * &p * &a;
        for z in m.complex_eigenvalues().iter() {
            assert!(
                z.norm() <= lambda * lambda * (1.0 + 1e-6),
                "{} {z}",
                part["partition"]
            );
        }
    }
    // P is positive definite, and the continuous certificate is there too.
    assert!(p.symmetric_eigenvalues().min() > 0.0);
    assert_eq!(v["continuous"]["feasible"], true);
    assert!(
        v["covers"]
            .as_str()
            .unwrap()
            .contains("arbitrary switching")
    );
}

/// The robust gains are stable in each partition alone, yet no common quadratic V exists
/// for the loop as it runs: exit 1, with a dual certificate that checks.
#[cfg(feature = "lmi")]
#[test]
fn certify_says_no_for_the_robust_gains_with_a_certificate() {
    let cfg = config("robust-1khz.toml");
    let (code, out, err) = design_status(&["--config", cfg.to_str().unwrap(), "--certify"]);
    assert_eq!(code, Some(1), "{err}");
    assert!(
        out.contains("NO common quadratic Lyapunov function"),
        "{out}"
    );
    assert!(out.contains("valid, no P exists"), "{out}");
    assert!(out.contains("Does not cover: stiction"), "{out}");
}

/// At 1 kHz no gain exists: exit 1 with the longest period; the config written at 2 kHz
/// carries gains that `--certify` proves, the source's weights and the period, and an
/// existing file is refused, untouched.
///
/// Not the shipped file's gains to the digit: the SDP at 2 kHz ends "almost solved" on a
/// flat optimum, and where on it depends on the machine's BLAS kernels (K_P 142.1 here
/// against the shipped 144.9, with the same code; 97 to 145 with the solver's
/// regularisation and equilibration settings alone). What holds on every machine is the
/// certificate, which is checked afresh outside the solver.
#[cfg(feature = "lmi")]
#[test]
fn synthesize_at_1_khz_and_at_2_khz() {
    let cfg = config("paper-exp2.toml");
    let (code, out, err) = design_status(&["--config", cfg.to_str().unwrap(), "--synthesize"]);
    assert_eq!(code, Some(1), "{err}");
    assert!(
        out.contains("at 1000 us with the one-period PDO delay"),
        "{out}"
    );
    assert!(
        out.contains("The longest period at which gains exist"),
        "{out}"
    );

    let dir = std::env::temp_dir().join(format!("hil-synth-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let written = dir.join("certified.toml");
    let _ = std::fs::remove_file(&written);
    let args = [
        "--config",
        cfg.to_str().unwrap(),
        "--synthesize",
        "--period",
        "500",
        "--write-config",
        written.to_str().unwrap(),
    ];
    let (code, printed, err) = design_status(&args);
    assert_eq!(code, Some(0), "{err}");
    let ours = hil_daemon::Config::load(&written).unwrap();
    // The gains written are the ones the run reports as synthesised.
    let g = ours.controller.gains.unwrap();
    let reported = format!(
        "Synthesised at 500 us: K_P = {}, K_V = {}, K_I = {}, K_U = {}",
        g.kp, g.kv, g.ki, g.ku
    );
    assert!(printed.contains(&reported), "{reported}\n{printed}");
    let source = hil_daemon::Config::load(&cfg).unwrap();
    assert_eq!(
        (ours.controller.q, ours.controller.r),
        (source.controller.q, source.controller.r)
    );
    assert_eq!(ours.cycle.period_us, 500);
    let (code, out, err) = design_status(&["--config", written.to_str().unwrap(), "--certify"]);
    assert_eq!(code, Some(0), "{out}{err}");
    assert_eq!(
        out.matches("common quadratic Lyapunov function FOUND")
            .count(),
        2,
        "both the continuous and the sampled loop: {out}"
    );
    let before = std::fs::read(&written).unwrap();
    let (code, _, err) = design_status(&args);
    assert_ne!(code, Some(0));
    assert!(
        err.contains("certified.toml") && err.contains("not replaced"),
        "{err}"
    );
    assert_eq!(std::fs::read(&written).unwrap(), before);
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Flags that make no sense together are refused by name.
#[test]
fn certify_flag_errors_name_the_flag() {
    let cfg = config("paper-exp2.toml");
    let (ok, _, err) = design(&["--config", cfg.to_str().unwrap(), "--certify", "--discrete"]);
    assert!(!ok && err.contains("--discrete"), "{err}");
    let (ok, _, err) = design(&["--config", cfg.to_str().unwrap(), "--period", "500"]);
    assert!(!ok && err.contains("--synthesize"), "{err}");
    let (ok, _, err) = design(&[
        "--config",
        cfg.to_str().unwrap(),
        "--synthesize",
        "--period",
        "0",
    ]);
    assert!(!ok && err.contains("--period"), "{err}");
}

/// Built without the solver, the flags say what is missing.
#[cfg(not(feature = "lmi"))]
#[test]
fn without_the_lmi_feature_certify_says_how_to_get_it() {
    let cfg = config("paper-exp2.toml");
    let (ok, _, err) = design(&["--config", cfg.to_str().unwrap(), "--certify"]);
    assert!(
        !ok && err.contains("--features lmi") && err.contains("libopenblas-dev"),
        "{err}"
    );
}
