//! A SIGINT that comes before a run listens for it (while the config is read and the gains
//! designed): the run stops before anything is begun, and the process lives to say so. A
//! test binary of its own: the signal flags are the process's.
#![allow(clippy::unwrap_used)] // test code: a panic is the failure report

use hil_daemon::config::{Config, Pace};
use hil_daemon::cycle::StopCause;
use hil_daemon::run::{self, Overrides, RunError};
use hil_tests::{repo_config, scratch_dir};

#[test]
fn a_sigint_before_the_run_stops_it_before_anything_is_begun() {
    run::watch_signals().unwrap();
    assert_eq!(run::signalled(), None);
    // Without the flags' handler this ends the test process.
    // SAFETY: raising a signal in this process, whose disposition was just set.
    assert_eq!(unsafe { libc::raise(libc::SIGINT) }, 0);
    assert_eq!(run::signalled(), Some(StopCause::Sigint));
    let dir = scratch_dir("early-sigint");
    let path = std::path::PathBuf::from(repo_config("paper-exp1.toml"));
    let text = std::fs::read_to_string(&path).unwrap();
    let cfg = Config::load(&path).unwrap();
    let o = Overrides {
        pace: Some(Pace::Lockstep),
        mcap: Some(dir.join("r.mcap")),
        ..Overrides::default()
    };
    let e = run::run(&cfg, &path, &text, &o).unwrap_err();
    assert!(matches!(e, RunError::Interrupted(StopCause::Sigint)), "{e}");
    assert_eq!(
        e.to_string(),
        "stopped by sigint before the bring-up: nothing was sent to the drive"
    );
    assert_eq!(StopCause::Sigint.exit_code(), 130);
    // No log begun.
    assert!(!dir.join("r.mcap").exists() && !dir.join("r-emulator.mcap").exists());
}
