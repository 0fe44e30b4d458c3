//! A Ctrl-C during the bring-up of a drive: the bring-up goes no further (the drive is
//! never enabled), the drive is brought back to switch on disabled, and the log is
//! finished. A test binary of its own: the signal is the process's.
#![allow(clippy::unwrap_used)] // test code: a panic is the failure report

use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use can_protocol::bus::InProcBus;
use can_protocol::cia402::State;
use hil_daemon::Config;
use hil_daemon::config::Pace;
use hil_daemon::cycle::StopCause;
use hil_daemon::master::{Left, Stage};
use hil_daemon::run::{self, Endpoints, Overrides, RunError};
use hil_tests::proxy::{From, Proxy, Verdict, controlword_written};
use hil_tests::{Scratch, repo_config};
use plant_emulator::runner::InProcEmulator;

#[test]
fn a_sigint_during_the_bring_up_leaves_the_drive_disabled_and_the_log_whole() {
    let dir = Scratch::new("bring-up-sigint");
    let path = PathBuf::from(repo_config("paper-exp2.toml"));
    let mut cfg = Config::load(&path).unwrap();
    cfg.cycle.pace = Pace::Asap;
    let (master_bus, drive_bus) = (InProcBus::new("master"), InProcBus::new("drive"));
    // The signal comes as the daemon writes "shutdown", the first CiA 402 transition on
    // the way to operation enabled.
    let written = Arc::new(Mutex::new(Vec::new()));
    let seen = Arc::clone(&written);
    let proxy = Proxy::spawn(&master_bus, &drive_bus, move |from, f| {
        if from == From::Master
            && let Some(cw) = controlword_written(f)
        {
            seen.lock().unwrap().push(cw);
            if cw == 0x0006 {
                // SAFETY: raising a signal in this process; the run's supervisor took
                // SIGINT before its bring-up began.
                assert_eq!(unsafe { libc::raise(libc::SIGINT) }, 0);
            }
        }
        Verdict::Forward
    });
    // The daemon's side first: both hear the drive's boot-up message.
    let endpoints = Endpoints {
        tokio_side: Box::new(master_bus.endpoint()),
        cycle_side: Box::new(master_bus.endpoint()),
    };
    let rotation = cfg.logging.rotation().unwrap();
    let emu = InProcEmulator::spawn(&drive_bus, &run::emulator_file(&cfg, rotation), None).unwrap();
    let mcap = dir.join("r.mcap");
    let o = Overrides {
        mcap: Some(mcap.clone()),
        json: true,
        ..Overrides::default()
    };
    let e = run::run_with(&cfg, &path, "", &o, Some(endpoints)).unwrap_err();
    drop(proxy);
    emu.stop().unwrap();

    let RunError::InterruptedBringUp { interrupted, .. } = &e else {
        panic!("not an interrupted bring-up: {e}");
    };
    assert_eq!(interrupted.cause, StopCause::Sigint);
    assert_eq!(interrupted.stage, Stage::Enabling);
    assert!(
        matches!(
            interrupted.left,
            Left::Disabled {
                state: State::SwitchOnDisabled,
                ..
            }
        ),
        "{e}"
    );
    // `hil-daemon run` exits with the signal's status.
    assert_eq!(e.stopped_in_order(), Some(StopCause::Sigint));
    // Shutdown, then disable voltage: never switched on, never enabled.
    assert_eq!(*written.lock().unwrap(), [0x0006, 0x0000], "{e}");
    assert_eq!(
        e.to_string(),
        format!(
            "stopped by sigint during the bring-up, while enabling the drive (NMT started, CiA 402 transitions): the drive was brought down to switch on disabled (statusword 0x0240, read back) (log: {})",
            mcap.display()
        )
    );
    // The log is finished: a complete MCAP, its bring-up frames in it.
    let back = hil_log::read_messages(&std::fs::read(&mcap).unwrap()).unwrap();
    assert!(!back.truncated);
    let topics: std::collections::BTreeSet<&str> =
        back.messages.iter().map(|(t, _, _)| t.as_str()).collect();
    assert!(topics.contains("/daemon/can/rx"), "{topics:?}");
}
