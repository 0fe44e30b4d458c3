//! A SIGINT that comes before a run listens for it (while the config is read and the gains
//! designed): the run stops before anything is begun, and the process lives to say so;
//! one that comes during an export or a recovery stops it with nothing written. A test
//! binary of its own: the signal flags are the process's.
#![allow(clippy::unwrap_used)] // test code: a panic is the failure report

use hil_daemon::config::{Config, Pace};
use hil_daemon::cycle::StopCause;
use hil_daemon::run::{self, Overrides, RunError};
use hil_tests::{Scratch, repo_config};
use hil_workbench::export::{ExportError, export};

#[test]
fn a_sigint_stops_a_run_before_anything_is_begun_and_an_export_with_nothing_replaced() {
    run::watch_signals().unwrap();
    assert_eq!(run::signalled(), None);
    let dir = Scratch::new("early-sigint");
    let path = std::path::PathBuf::from(repo_config("paper-exp1.toml"));
    let text = std::fs::read_to_string(&path).unwrap();
    let cfg = Config::load(&path).unwrap();
    let overrides = |mcap: &str| Overrides {
        pace: Some(Pace::Lockstep),
        duration_s: Some(1.0),
        mcap: Some(dir.join(mcap)),
        ..Overrides::default()
    };
    // Before the signal: a run, to export afterwards.
    run::run(&cfg, &path, &text, &overrides("before.mcap")).unwrap();
    let csv = dir.join("csv");
    std::fs::create_dir_all(&csv).unwrap();
    std::fs::write(csv.join("cycles.csv"), "an earlier export\n").unwrap();

    // Without the flags' handler this ends the test process.
    // SAFETY: raising a signal in this process, whose disposition was just set.
    assert_eq!(unsafe { libc::raise(libc::SIGINT) }, 0);
    assert_eq!(run::signalled(), Some(StopCause::Sigint));
    let e = run::run(&cfg, &path, &text, &overrides("r.mcap")).unwrap_err();
    assert!(matches!(e, RunError::Interrupted(StopCause::Sigint)), "{e}");
    assert_eq!(
        e.to_string(),
        "stopped by sigint before the bring-up: nothing was sent to the drive"
    );
    assert_eq!(StopCause::Sigint.exit_code(), 130);
    // No log begun.
    assert!(!dir.join("r.mcap").exists() && !dir.join("r-emulator.mcap").exists());

    // An export stops at its first message, and leaves the directory as it was.
    let (run_log, emu_log) = (dir.join("before.mcap"), dir.join("before-emulator.mcap"));
    let e = export(&run_log, Some(&emu_log), &csv).unwrap_err();
    assert!(
        matches!(e, ExportError::Interrupted(StopCause::Sigint)),
        "{e}"
    );
    let names: Vec<String> = std::fs::read_dir(&csv)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names, ["cycles.csv"]);
    assert_eq!(
        std::fs::read_to_string(csv.join("cycles.csv")).unwrap(),
        "an earlier export\n"
    );
    let fresh = dir.join("fresh");
    assert!(export(&run_log, None, &fresh).is_err());
    assert!(!fresh.exists());
    // A recovery, as `hil-daemon recover` asks it to stop, leaves no output.
    let out = dir.join("recovered.mcap");
    let e = hil_log::recover_until(&run_log, &out, &|| run::signalled().is_some()).unwrap_err();
    assert!(matches!(e, hil_log::ReadError::Stopped { .. }), "{e}");
    assert!(!out.exists() && !dir.join("recovered.mcap.partial").exists());
}
