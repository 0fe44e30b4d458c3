//! `hil-daemon run` against the emulator on the in-process bus: bring-up and its failures,
//! the paper's experiments in virtual time, and every safe-stop cause.
#![allow(clippy::unwrap_used)] // test code: a panic is the failure report

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use can_protocol::bus::{AsyncBus, Bus, InProcBus};
use can_protocol::cia402::State;
use can_protocol::emcy::Emcy;
use can_protocol::sdo::{InitiateData, SdoAbortCode, SdoRequest, SdoResponse};
use can_protocol::{CanFrame, NodeId};
use hil_daemon::Config;
use hil_daemon::config::Pace;
use hil_daemon::cycle::StopCause;
use hil_daemon::master::{self, BringUp, BringUpError};
use hil_daemon::run::{self, Endpoints, Overrides, RunReport};
use hil_log::read_messages;
use hil_tests::Scratch;
use hil_tests::proxy::{From, Proxy, Verdict, controlword_written};
use plant_emulator::EmulatorFile;
use plant_emulator::runner::InProcEmulator;

fn config_path(name: &str) -> PathBuf {
    PathBuf::from(hil_tests::repo_config(name))
}

fn load(name: &str) -> Config {
    let mut c = Config::load(&config_path(name)).unwrap();
    c.cycle.pace = Pace::Asap;
    c
}

fn emulator_file(c: &Config) -> EmulatorFile {
    run::emulator_file(c, c.logging.rotation().expect("a checked config"))
}

/// A runtime for the tokio side's calls (bring-up, SDO), as the daemon's supervisor has.
fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
}

/// The daemon's two endpoints of `master_bus`. Opened before a drive on that bus boots,
/// both hear its boot-up message; opened while it boots, one of them may miss it.
fn daemon_endpoints(master_bus: &InProcBus) -> Endpoints {
    Endpoints {
        tokio_side: Box::new(master_bus.endpoint()),
        cycle_side: Box::new(master_bus.endpoint()),
    }
}

/// The daemon on two endpoints of `master_bus`, logging to `mcap`.
fn run_daemon_on(master_bus: &InProcBus, cfg: &Config, mcap: &Path) -> RunReport {
    run_daemon_with(daemon_endpoints(master_bus), cfg, mcap)
}

/// The daemon on `endpoints`, logging to `mcap`.
fn run_daemon_with(endpoints: Endpoints, cfg: &Config, mcap: &Path) -> RunReport {
    let o = Overrides {
        mcap: Some(mcap.to_owned()),
        json: true,
        ..Overrides::default()
    };
    run::run_with(
        cfg,
        &config_path("paper-exp2.toml"),
        "",
        &o,
        Some(endpoints),
    )
    .unwrap()
}

/// Runs the daemon against an emulator behind a proxy with `rule`; with `sync_source`, a
/// third node on the daemon's side produces SYNC (a second producer, beside the daemon's,
/// from its first RPDO1 on, each after an RPDO1; or the producer a follower follows).
fn run_with_sync_source(cfg: &Config, mcap: &Path, sync_source: bool) -> RunReport {
    run_with_sync_until(cfg, mcap, sync_source, u32::MAX, Then::Ends)
}

/// What the SYNC producer beside the daemon does once it heard a number of RPDO1s.
#[derive(Clone, Copy, Debug)]
enum Then {
    /// Its run ends: no SYNC from then on.
    Ends,
    /// Its SYNC comes at this period from then on.
    Every(Duration),
    /// A second producer joins it, at the same period (at whatever phase it starts).
    Joined,
    /// Its run ends as the daemon's safe stop asks its drive for a quick stop (controlword
    /// 0x0002 in an RPDO1): both were stopped at once (one `systemctl stop` for two
    /// units), whatever the count.
    EndsAtTheQuickStop,
}

/// A producer's period after the one at `next`, `step` long; past ones the host held it up
/// beyond are skipped, as a producer skips them, rather than sent in a burst.
fn next_period(next: std::time::Instant, step: Duration) -> std::time::Instant {
    let now = std::time::Instant::now();
    let mut next = next + step;
    while next + step <= now {
        next += step;
    }
    next
}

/// [`run_with_sync_source`], the producer's SYNC doing `then` once `rpdos` RPDO1s came.
fn run_with_sync_until(
    cfg: &Config,
    mcap: &Path,
    sync_source: bool,
    rpdos: u32,
    then: Then,
) -> RunReport {
    use can_protocol::bus::{Bus, CanFilter};
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, Ordering};
    let (master_bus, drive_bus) = (InProcBus::new("master"), InProcBus::new("drive"));
    let emu = InProcEmulator::spawn(&drive_bus, &emulator_file(cfg), None).unwrap();
    let proxy = Proxy::spawn(&master_bus, &drive_bus, forward);
    let done = Arc::new(AtomicBool::new(false));
    // A second producer beside the daemon's own SYNC comes once the run is under way
    // (from the start, the bring-up refuses the bus). The producer a follower follows is
    // there from the start, SYNC at the period (by absolute deadlines), as the follower's
    // bring-up must hear it; in asap, from the daemon's first RPDO1 on, each SYNC after an
    // RPDO1 (virtual time).
    let follower = !cfg.cycle.sync_producer;
    let paced = follower && cfg.cycle.pace == Pace::Realtime;
    let period = Duration::from_micros(cfg.cycle.period_us.into());
    // Told once `rpdos` RPDO1s came: a second producer joins then.
    let (join_now, join_at) = std::sync::mpsc::channel::<()>();
    let producer = sync_source.then(|| {
        let ep = master_bus.endpoint();
        ep.set_filters(&[CanFilter::standard(0x201)]).unwrap();
        let done = Arc::clone(&done);
        std::thread::spawn(move || {
            let mut next = std::time::Instant::now();
            // RPDO1s heard: the run is under way from the first.
            let mut heard = 0;
            let mut join_now = Some(join_now);
            let quick_stop = std::cell::Cell::new(false);
            // An RPDO1 read by `until`, if one came.
            let rpdo_by = |until| match ep.read_frame_deadline(until) {
                Ok(Some(r)) => {
                    if r.frame.data().get(..2) == Some(&[0x02, 0x00][..]) {
                        quick_stop.set(true);
                    }
                    true
                }
                _ => false,
            };
            while !done.load(Ordering::Relaxed) {
                let after = heard >= rpdos;
                let ended = match then {
                    Then::Ends => after,
                    Then::EndsAtTheQuickStop => quick_stop.get(),
                    _ => false,
                };
                if (follower || heard > 0) && !ended {
                    ep.write_frame(&CanFrame::standard(0x080, &[])).unwrap();
                }
                let until = if paced || (follower && heard == 0) {
                    let step = match then {
                        Then::Every(p) if after => p,
                        _ => period,
                    };
                    next = next_period(next, step);
                    next
                } else {
                    std::time::Instant::now() + Duration::from_millis(5)
                };
                let mut rpdo = rpdo_by(until);
                heard += u32::from(rpdo);
                // Paced: the RPDO1s of the period read until its end.
                while paced && rpdo {
                    rpdo = rpdo_by(until);
                    heard += u32::from(rpdo);
                }
                if heard >= rpdos
                    && let Some(tx) = join_now.take()
                {
                    let _ = tx.send(());
                }
            }
        })
    });
    let joined = matches!(then, Then::Joined).then(|| {
        let ep = master_bus.endpoint();
        ep.set_filters(&[]).unwrap();
        let done = Arc::clone(&done);
        std::thread::spawn(move || {
            // None: the producer ended before, and so did the run.
            if join_at.recv().is_err() {
                return;
            }
            let mut next = std::time::Instant::now();
            while !done.load(Ordering::Relaxed) {
                ep.write_frame(&CanFrame::standard(0x080, &[])).unwrap();
                next = next_period(next, period);
                std::thread::sleep(next.saturating_duration_since(std::time::Instant::now()));
            }
        })
    });
    let report = run_daemon_on(&master_bus, cfg, mcap);
    done.store(true, Ordering::Relaxed);
    for p in producer.into_iter().chain(joined) {
        p.join().unwrap();
    }
    drop(proxy);
    emu.stop().unwrap();
    report
}

#[test]
fn the_cycle_can_follow_another_sync_producer() {
    for pace in [Pace::Asap, Pace::Realtime] {
        follows_another_sync_producer(pace);
    }
}

/// `paper-exp2.toml` as a realtime follower of another SYNC producer, for `duration_s`:
/// slack for a loaded host while the producer runs, and 20 waits of 10 periods for a SYNC
/// once it has ended.
fn realtime_follower(duration_s: f64) -> Config {
    let mut cfg = load("paper-exp2.toml");
    cfg.cycle.sync_producer = false;
    cfg.cycle.pace = Pace::Realtime;
    cfg.run.duration_s = duration_s;
    cfg.limits.max_missed_feedback = Some(20);
    cfg
}

#[test]
fn a_follower_whose_producer_ends_first_stops_and_disables_its_drive_by_sdo() {
    let dir = Scratch::new("daemon-producer-ends");
    let mut cfg = realtime_follower(30.0);
    // The producer's run ends after 300 of the follower's commands: no SYNC from then on,
    // so no PDO either, the safe stop's included (a drive takes a synchronous RPDO at SYNC).
    // The drive shows each transition at once, or 30 ms after its controlword (a drive
    // that engages its brake before it disables): the end's disable by SDO is confirmed
    // by reading the statusword until it shows, not once. The drive does not watch SYNC
    // (its own SYNC-loss fault would come first otherwise): it is found still enabled.
    cfg.emulator.sync_loss_periods = 1_000_000;
    for state_change_ms in [0, 30] {
        cfg.emulator.quirks.state_change_ms = state_change_ms;
        let mcap = dir.join(format!("s{state_change_ms}.mcap"));
        let r = run_with_sync_until(&cfg, &mcap, true, 300, Then::Ends);
        assert_eq!(r.stop_cause, StopCause::NoFeedback, "{r:#?}");
        assert!(r.cycles >= 300 && r.cycles < 1000, "{r:#?}");
        // Its state by SDO, and disabled that way.
        assert_eq!(r.final_state_from, "sdo", "{state_change_ms}: {r:#?}");
        assert_eq!(
            r.final_state,
            Some(State::SwitchOnDisabled),
            "{state_change_ms}: {r:#?}"
        );
        assert!(r.stop_confirmed, "{state_change_ms}: {r:#?}");
        assert!(r.drive.released, "{state_change_ms}: {r:#?}");
    }
}

/// A realtime follower and its SYNC producer stopped at once (a shutdown stops both): the
/// producer's SYNC ends as the follower's safe stop asks for the quick stop, so the drive
/// takes no more of the stop's commands and sends no more TPDOs. The stop its TPDOs did not
/// confirm goes on by SDO, as a stop without PDOs does: the drive, found enabled, is
/// disabled by SDO and confirmed so (it was left enabled, its stop unconfirmed, with its
/// own reaction to the heartbeat's end to come).
#[test]
fn a_follower_whose_producer_stops_during_its_safe_stop_disables_its_drive_by_sdo() {
    let dir = Scratch::new("daemon-producer-stops-too");
    let mut cfg = realtime_follower(0.5);
    // The drive does not watch SYNC: its own SYNC-loss fault would come first otherwise.
    cfg.emulator.sync_loss_periods = 1_000_000;
    let r = run_with_sync_until(
        &cfg,
        &dir.join("s.mcap"),
        true,
        u32::MAX,
        Then::EndsAtTheQuickStop,
    );
    assert_eq!(r.stop_cause, StopCause::Duration, "{r:#?}");
    assert_eq!(r.final_state_from, "sdo", "{r:#?}");
    assert_eq!(r.final_state, Some(State::SwitchOnDisabled), "{r:#?}");
    assert!(r.stop_confirmed, "{r:#?}");
    assert!(r.drive.released, "{r:#?}");
}

/// A realtime follower whose SYNC, after 300 of its commands, comes at another period
/// (its producer restarted with another config) or with a second producer's between (one
/// started beside it): its gains are for the period it checked at the bring-up, so the run
/// stops, with the usual safe stop (the SYNC still comes, so the drive takes it).
#[test]
fn a_follower_stops_when_the_sync_it_follows_changes_period_or_gets_a_second_producer() {
    let dir = Scratch::new("daemon-followed-changes");
    let cfg = realtime_follower(30.0);
    for then in [
        Then::Every(Duration::from_millis(2)),
        Then::Every(Duration::from_micros(500)),
        Then::Joined,
    ] {
        let r = run_with_sync_until(&cfg, &dir.join(format!("{then:?}.mcap")), true, 300, then);
        assert_safe(&r, StopCause::SyncPeriod);
        assert!(r.cycles >= 300 && r.cycles < 1000, "{then:?}: {r:#?}");
    }
}

fn follows_another_sync_producer(pace: Pace) {
    let dir = Scratch::new("daemon-sync-follower");
    let mut cfg = load("paper-exp2.toml");
    cfg.cycle.sync_producer = false;
    cfg.cycle.pace = pace;
    cfg.run.duration_s = 1.0;
    // Slack for a loaded host (realtime, beside the rest of the suite).
    cfg.limits.max_missed_feedback = Some(1000);
    let r = run_with_sync_source(&cfg, &dir.join("s.mcap"), true);
    assert_safe(&r, StopCause::Duration);
    if pace == Pace::Realtime {
        // Paced by the producer's SYNC, one cycle a SYNC: a period the host held the cycle
        // past is skipped and counted, and most SYNCs have their cycle (a follower that
        // slept to deadlines of its own took every other SYNC: 492 cycles, 510 skipped).
        assert_eq!(r.cycles + r.overruns, 1000, "{pace:?}");
        assert!(
            r.overruns < r.cycles,
            "{} skipped, {} run",
            r.overruns,
            r.cycles
        );
        // Its wake-up is timed from each SYNC's arrival.
        assert_eq!(r.timing_us.wake_latency.count, r.cycles);
    } else {
        assert_eq!(r.cycles, 1000, "{pace:?}");
    }
    // The daemon itself sent no SYNC during the cycle.
    let back = read_messages(&std::fs::read(dir.join("s.mcap")).unwrap()).unwrap();
    let own_syncs = back
        .messages
        .iter()
        .filter(|(t, _, j)| t == "/daemon/can/tx" && j.contains("\"text\":\"080#\""))
        .count();
    assert_eq!(own_syncs, 0);
}

/// A run on a bus where another master sends `frame` every `period`: its error, and the
/// COB-IDs of what reached the drive from the daemon's side.
fn run_beside_another_master(frame: CanFrame, period: Duration) -> (run::RunError, Vec<u16>) {
    let cfg = load("paper-exp2.toml");
    assert!(cfg.cycle.sync_producer);
    run_of_beside(&cfg, "another-master", frame, period)
}

/// [`run_beside_another_master`] with `cfg`, in a scratch directory named by `name`.
fn run_of_beside(
    cfg: &Config,
    name: &str,
    frame: CanFrame,
    period: Duration,
) -> (run::RunError, Vec<u16>) {
    use can_protocol::bus::Bus;
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::{Arc, Mutex};
    let dir = Scratch::new(&format!("daemon-{name}"));
    let (master_bus, drive_bus) = (InProcBus::new("master"), InProcBus::new("drive"));
    // What reaches the drive from the daemon's side.
    let reached = Arc::new(Mutex::new(Vec::new()));
    let seen = Arc::clone(&reached);
    let proxy = Proxy::spawn(&master_bus, &drive_bus, move |from, f| {
        if from == From::Master {
            seen.lock().unwrap().push(f.standard_id().unwrap_or(0));
        }
        Verdict::Forward
    });
    let endpoints = daemon_endpoints(&master_bus);
    let emu = InProcEmulator::spawn(&drive_bus, &emulator_file(cfg), None).unwrap();
    let done = Arc::new(AtomicBool::new(false));
    let other = master_bus.endpoint();
    let other_done = Arc::clone(&done);
    let producer = std::thread::spawn(move || {
        // The first frame a period after the start: none queued for the daemon before it
        // listens, so a slow cadence is heard by its window or not at all.
        std::thread::sleep(period);
        while !other_done.load(Ordering::Relaxed) {
            other.write_frame(&frame).unwrap();
            std::thread::sleep(period);
        }
    });
    let o = Overrides {
        mcap: Some(dir.join("r.mcap")),
        json: true,
        ..Overrides::default()
    };
    let path = config_path("paper-exp2.toml");
    let e = run::run_with(cfg, &path, "", &o, Some(endpoints)).unwrap_err();
    done.store(true, Ordering::Relaxed);
    producer.join().unwrap();
    drop(proxy);
    emu.stop().unwrap();
    let reached = reached.lock().unwrap().clone();
    (e, reached)
}

#[test]
fn a_bring_up_refuses_a_bus_where_another_master_sends_sync_rpdos_sdo_requests_or_its_heartbeat() {
    let sdo_read = SdoRequest::InitiateUpload {
        index: 0x6041,
        sub: 0,
    }
    .encode(0x601);
    let ms = Duration::from_millis;
    for (frame, period, said) in [
        // Another master's 1 kHz SYNC.
        (
            CanFrame::standard(0x080, &[]),
            ms(1),
            "SYNC frame(s) (COB-ID 0x080)",
        ),
        // Its commands to the drive, event-driven, without a SYNC: at 1 kHz, and as a PLC
        // sends them every 150 ms: heard within the 250 ms window (the drive's boot-up, heard
        // at once, does not end it).
        (
            CanFrame::standard(0x201, &[0x0F, 0, 0, 0]),
            ms(1),
            "RPDO(s) to node 1 (COB-ID 0x201)",
        ),
        (
            CanFrame::standard(0x201, &[0x0F, 0, 0, 0]),
            ms(150),
            "RPDO(s) to node 1 (COB-ID 0x201)",
        ),
        // A tool reading the drive over its one SDO channel, every 150 ms.
        (
            sdo_read,
            ms(150),
            "SDO request(s) to node 1 (COB-ID 0x601, another SDO client)",
        ),
        // Another master on the daemon's own node-ID (bus.master_node_id, 127 by default:
        // a second daemon for a second drive, say), its heartbeat every 100 ms: the drive
        // would watch both as one.
        (
            CanFrame::standard(0x77F, &[0x05]),
            ms(100),
            "heartbeat(s) of node 127 (COB-ID 0x77F), this daemon's own node-ID",
        ),
    ] {
        let id = frame.standard_id().unwrap();
        let (e, reached) = run_beside_another_master(frame, period);
        let run::RunError::BringUp {
            source: BringUpError::AnotherMaster { heard, .. },
            ..
        } = &e
        else {
            panic!("0x{id:03X}: not refused for another master: {e}");
        };
        assert!(heard.any(), "0x{id:03X}: {heard:?}");
        let text = e.to_string();
        assert!(
            text.contains(said) && text.contains("another master is running on this bus"),
            "{text}"
        );
        // The hint for a SYNC producer only where SYNC was heard.
        assert_eq!(
            text.contains("cycle.sync_producer = false"),
            id == 0x080,
            "{text}"
        );
        // The hint for a node-ID of its own only where that node's heartbeat was heard.
        assert_eq!(
            text.contains("give this daemon a node-ID of its own (bus.master_node_id = 127)"),
            id == 0x77F,
            "{text}"
        );
        // Nothing was sent, not even the daemon's heartbeat: only the other's frames.
        assert!(
            reached.iter().all(|&r| r == id),
            "0x{id:03X}: {reached:03X?}"
        );
    }
}

#[test]
fn a_follower_is_refused_without_a_sync_to_follow_or_with_one_at_another_period() {
    let mut cfg = load("paper-exp2.toml");
    cfg.cycle.sync_producer = false;
    cfg.cycle.pace = Pace::Realtime;
    let sync = CanFrame::standard(0x080, &[]);
    // No SYNC producer on the bus: only another drive's TPDO1, every millisecond.
    let other = CanFrame::standard(0x182, &[0x37, 0x02, 0, 0, 0, 0, 0, 0]);
    let (e, reached) = run_of_beside(&cfg, "follower", other, Duration::from_millis(1));
    let text = e.to_string();
    assert!(
        matches!(
            &e,
            run::RunError::BringUp {
                source: BringUpError::NoSyncToFollow { heard: 0, .. },
                ..
            }
        ),
        "{text}"
    );
    assert!(
        text.contains("0 SYNC frame(s) (COB-ID 0x080) heard")
            && text.contains("no SYNC producer to follow")
            && text.contains("start this bus's SYNC producer first"),
        "{text}"
    );
    assert!(reached.iter().all(|&r| r == 0x182), "{reached:03X?}");
    // A producer every 2 ms, for gains meant for 1 ms.
    let (e, reached) = run_of_beside(&cfg, "follower", sync, Duration::from_millis(2));
    let text = e.to_string();
    let run::RunError::BringUp {
        source:
            BringUpError::SyncPeriod {
                measured,
                intervals,
                period_us: 1000,
                ..
            },
        ..
    } = &e
    else {
        panic!("not refused for the SYNC's period: {text}");
    };
    assert!(*measured >= Duration::from_millis(2), "{text}");
    assert!(*intervals >= 3, "{text}");
    assert!(
        text.contains("not every cycle.period_us = 1000 us, the period the gains are for"),
        "{text}"
    );
    assert!(reached.iter().all(|&r| r == 0x080), "{reached:03X?}");
}

/// Runs the daemon against an emulator behind a proxy with `rule`.
fn run_through(
    cfg: &Config,
    mcap: &Path,
    rule: impl FnMut(From, &CanFrame) -> Verdict + Send + 'static,
) -> RunReport {
    let (master_bus, drive_bus) = (InProcBus::new("master"), InProcBus::new("drive"));
    let emu = InProcEmulator::spawn(&drive_bus, &emulator_file(cfg), None).unwrap();
    let proxy = Proxy::spawn(&master_bus, &drive_bus, rule);
    let report = run_daemon_on(&master_bus, cfg, mcap);
    drop(proxy);
    emu.stop().unwrap();
    report
}

fn forward(_: From, _: &CanFrame) -> Verdict {
    Verdict::Forward
}

/// `analyze` of a daemon MCAP.
fn analysis(mcap: &Path) -> hil_workbench::analyze::Analysis {
    let name = mcap.display().to_string();
    let back = hil_workbench::analyze::read(&name, &std::fs::read(mcap).unwrap()).unwrap();
    hil_workbench::analyze::analyze(
        (&name, &back),
        None,
        hil_workbench::analyze::Options {
            band_fraction: 0.02,
        },
    )
    .unwrap()
}

/// The MCAP is complete and readable; returns the `/control/cycle` messages.
fn cycles(mcap: &Path) -> Vec<String> {
    let back = read_messages(&std::fs::read(mcap).unwrap()).unwrap();
    assert!(!back.truncated, "{} is not complete", mcap.display());
    back.messages
        .into_iter()
        .filter(|(t, _, _)| t == "/control/cycle")
        .map(|(_, _, j)| j)
        .collect()
}

fn assert_safe(r: &RunReport, cause: StopCause) {
    assert_eq!(r.stop_cause, cause, "{r:#?}");
    assert!(
        r.stop_confirmed,
        "the drive confirmed zero torque and disabled: {r:#?}"
    );
    assert!(r.drive.released, "stopped, it no longer watches the daemon");
    assert!(
        matches!(
            r.final_state,
            Some(State::SwitchOnDisabled | State::ReadyToSwitchOn | State::Fault)
        ),
        "{:?}",
        r.final_state
    );
}

#[test]
fn papers_experiments_run_to_completion_deterministically() {
    let dir = Scratch::new("daemon-determinism");
    for name in ["paper-exp1.toml", "paper-exp2.toml"] {
        let mut cfg = load(name);
        // Identical inputs give identical runs; a feedback deadline missed because the
        // shared test machine stalled would change the inputs. So: deadlines no stall on
        // this machine reaches, and both runs must show no miss.
        cfg.cycle.feedback_timeout_us = Some(500_000);
        cfg.emulator.sync_loss_periods = 10_000;
        let (a, b) = (
            dir.join(format!("{name}-a.mcap")),
            dir.join(format!("{name}-b.mcap")),
        );
        let ra = run_through(&cfg, &a, forward);
        let rb = run_through(&cfg, &b, forward);
        assert_safe(&ra, StopCause::Duration);
        assert_eq!(ra.cycles, 10_000, "{name}: 10 s at 1 kHz");
        assert_eq!((ra.missed_feedback, ra.exit_code), (0, 0));
        // No socket, no kernel stamps to miss.
        assert_eq!(ra.frames_stamped_on_read, None);
        assert_eq!((rb.missed_feedback, rb.exit_code), (0, 0));
        let (ca, cb) = (cycles(&a), cycles(&b));
        assert_eq!(ca.len(), 10_000);
        assert!(ca == cb, "{name}: two runs gave different cycle records");
        assert_eq!(ra.final_error_rad, rb.final_error_rad);
    }
}

#[test]
fn a_drive_stopped_at_the_end_no_longer_watches_the_daemons_heartbeat() {
    let dir = Scratch::new("daemon-release");
    let mut cfg = load("paper-exp2.toml");
    cfg.run.duration_s = 0.2;
    let (master_bus, drive_bus) = (InProcBus::new("master"), InProcBus::new("drive"));
    let proxy = Proxy::spawn(&master_bus, &drive_bus, forward);
    let endpoints = daemon_endpoints(&master_bus);
    let emu = InProcEmulator::spawn(&drive_bus, &emulator_file(&cfg), None).unwrap();
    let r = run_daemon_with(endpoints, &cfg, &dir.join("r.mcap"));
    assert_safe(&r, StopCause::Duration);
    // The bring-up had it watch the daemon; the end cleared that, on the drive itself.
    assert!(
        r.drive
            .plan
            .writes
            .iter()
            .any(|w| (w.index, w.sub) == (0x1016, 1)),
        "{:?}",
        r.drive.plan.writes
    );
    let mut beside = AsyncBus::new(Box::new(drive_bus.endpoint())).unwrap();
    let rt = runtime();
    let watch = rt
        .block_on(async {
            master::Sdo::new(
                &mut beside,
                NodeId::new(1).unwrap(),
                Duration::from_millis(300),
            )
            .read_uint(0x1016, 1, 4)
            .await
        })
        .unwrap();
    assert_eq!(watch, 0);
    drop((beside, proxy));
    emu.stop().unwrap();
}

#[test]
fn missing_feedback_stops_safely() {
    let dir = Scratch::new("daemon-nofeedback");
    let mut cfg = load("paper-exp2.toml");
    // Drop every TPDO of SYNCs 500..508: five in a row stop the run; the drive answers
    // again in time for the safe stop.
    cfg.emulator.faults.drop_burst_start = 500;
    cfg.emulator.faults.drop_burst_len = 8;
    let r = run_through(&cfg, &dir.join("m.mcap"), forward);
    assert_safe(&r, StopCause::NoFeedback);
    assert_eq!(r.missed_feedback, 5);
    assert_eq!(r.exit_code, 1);
    cycles(&dir.join("m.mcap"));
}

#[test]
fn lost_drive_heartbeat_stops_safely() {
    let dir = Scratch::new("daemon-heartbeat");
    let mut cfg = load("paper-exp2.toml");
    // Long enough that only the heartbeat can end it.
    cfg.run.duration_s = 600.0;
    let mut seen = 0;
    let r = run_through(&cfg, &dir.join("h.mcap"), move |from, f| {
        if from == From::Drive && f.standard_id() == Some(0x701) {
            seen += 1;
            if seen > 4 {
                return Verdict::Drop;
            }
        }
        Verdict::Forward
    });
    assert_safe(&r, StopCause::HeartbeatLost);
    cycles(&dir.join("h.mcap"));
}

#[test]
fn an_emcy_stops_safely() {
    let dir = Scratch::new("daemon-emcy");
    let cfg = load("paper-exp2.toml");
    let mut tpdos = 0;
    let emcy = Emcy {
        node: NodeId::new(1).unwrap(),
        error_code: 0x2310,
        error_register: 0x03,
        manufacturer: [0; 5],
    }
    .encode();
    let r = run_through(&cfg, &dir.join("e.mcap"), move |from, f| {
        if from == From::Drive && f.standard_id() == Some(0x181) {
            tpdos += 1;
            if tpdos == 300 {
                return Verdict::ForwardThen(vec![emcy]);
            }
        }
        Verdict::Forward
    });
    assert_safe(&r, StopCause::Emcy);
    cycles(&dir.join("e.mcap"));
    let back = read_messages(&std::fs::read(dir.join("e.mcap")).unwrap()).unwrap();
    assert!(
        back.messages
            .iter()
            .any(|(t, _, j)| t == "/drive/state" && j.contains("8976")),
        "EMCY 0x2310 logged"
    );
    let a = analysis(&dir.join("e.mcap"));
    assert_eq!(a.emcys.len(), 1, "{:?}", a.emcys);
    assert_eq!((a.emcys[0].code, a.emcys[0].register), (0x2310, 0x03));
    assert_eq!(a.emcys[0].meaning, "continuous overcurrent");
    assert_eq!(a.stop_cause.as_deref(), Some("emcy"));
}

#[test]
fn a_drive_fault_in_the_statusword_stops_safely() {
    let dir = Scratch::new("daemon-fault");
    let cfg = load("paper-exp2.toml");
    let mut rpdos = 0;
    let r = run_through(&cfg, &dir.join("f.mcap"), move |from, f| {
        match (from, f.standard_id()) {
            // Cut one RPDO short: the drive faults (0x8210) ...
            (From::Master, Some(0x201)) => {
                rpdos += 1;
                if rpdos == 400 {
                    return Verdict::Replace(CanFrame::standard(0x201, &f.data()[..3]));
                }
                Verdict::Forward
            }
            // ... and its EMCY is lost, so only the statusword tells.
            (From::Drive, Some(0x081)) => Verdict::Drop,
            _ => Verdict::Forward,
        }
    });
    assert_safe(&r, StopCause::DriveFault);
    assert_eq!(r.final_state, Some(State::Fault));
    cycles(&dir.join("f.mcap"));
}

#[test]
fn position_and_velocity_limits_stop_safely() {
    let dir = Scratch::new("daemon-limits");
    let mut cfg = load("paper-exp1.toml");
    cfg.limits.max_position_rad = 0.5;
    assert_safe(
        &run_through(&cfg, &dir.join("p.mcap"), forward),
        StopCause::PositionLimit,
    );
    cycles(&dir.join("p.mcap"));
    let mut cfg = load("paper-exp1.toml");
    cfg.limits.max_velocity_rad_per_s = 0.5;
    assert_safe(
        &run_through(&cfg, &dir.join("v.mcap"), forward),
        StopCause::VelocityLimit,
    );
    cycles(&dir.join("v.mcap"));
}

// ---- bring-up ------------------------------------------------------------------------

fn bring(cfg: &Config, timeout_ms: u64) -> BringUp<'_> {
    let mut input =
        hil_daemon::run::plan_input(cfg, NodeId::new(1).unwrap(), NodeId::new(127).unwrap());
    input.drive_heartbeat_ms = 50;
    input.master_heartbeat_ms = 50;
    BringUp {
        input,
        timeout: Duration::from_millis(timeout_ms),
        mode_timeout: Duration::from_millis(timeout_ms),
        sdo_timeout: Duration::from_millis(timeout_ms),
        sdo_retries: 0,
        stop_timeout: Duration::from_millis(timeout_ms),
        listen: Some(Duration::from_millis(50)),
        realtime: cfg.cycle.pace == hil_daemon::config::Pace::Realtime,
        on_air: None,
    }
}

/// Bring-up against the emulator behind a proxy with `rule`, or against nothing.
fn bring_up(
    with_drive: bool,
    rule: impl FnMut(From, &CanFrame) -> Verdict + Send + 'static,
) -> Result<master::DriveInfo, BringUpError> {
    bring_up_of(&load("paper-exp2.toml"), with_drive, |_| {}, rule)
}

/// [`bring_up`] of `cfg`'s drive, its [`BringUp`] as `tune` leaves it.
fn bring_up_of(
    cfg: &Config,
    with_drive: bool,
    tune: impl FnOnce(&mut BringUp<'_>),
    rule: impl FnMut(From, &CanFrame) -> Verdict + Send + 'static,
) -> Result<master::DriveInfo, BringUpError> {
    let (master_bus, drive_bus) = (InProcBus::new("master"), InProcBus::new("drive"));
    let _proxy = Proxy::spawn(&master_bus, &drive_bus, rule);
    let mut async_bus = AsyncBus::new(Box::new(master_bus.endpoint())).unwrap();
    let rt = runtime();
    let emu =
        with_drive.then(|| InProcEmulator::spawn(&drive_bus, &emulator_file(cfg), None).unwrap());
    let mut b = bring(cfg, 300);
    tune(&mut b);
    let result = rt.block_on(master::bring_up(&mut async_bus, &b));
    drop(emu);
    result
}

/// SDO downloads (index, value), in order.
type Downloads = std::sync::Arc<std::sync::Mutex<Vec<(u16, Vec<u8>)>>>;

/// The SDO downloads of the daemon's frames into `to`.
fn downloads_into(to: &Downloads) -> impl FnMut(From, &CanFrame) -> Verdict + Send + 'static {
    let to = std::sync::Arc::clone(to);
    move |from, f| {
        if from == From::Master
            && let Ok(SdoRequest::InitiateDownload { index, data, .. }) =
                SdoRequest::decode(f, 0x601)
        {
            let bytes = data.expedited_bytes().unwrap_or_default().to_vec();
            to.lock().unwrap().push((index, bytes));
        }
        Verdict::Forward
    }
}

/// A bring-up whose drive's first `lost` answers to the 0x1000 upload never arrive, with
/// `retries`: its result, the 0x1000 uploads and the timeout aborts the daemon sent.
fn bring_up_losing_answers(
    lost: u32,
    retries: u32,
) -> (Result<master::DriveInfo, BringUpError>, u32, u32) {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicU32, Ordering};
    let (uploads, aborts) = (Arc::new(AtomicU32::new(0)), Arc::new(AtomicU32::new(0)));
    let (u, a) = (Arc::clone(&uploads), Arc::clone(&aborts));
    let mut dropped = 0;
    let result = bring_up_of(
        &load("paper-exp2.toml"),
        true,
        |b| {
            b.sdo_timeout = Duration::from_millis(100);
            b.sdo_retries = retries;
        },
        move |from, f| {
            if from == From::Master {
                match SdoRequest::decode(f, 0x601) {
                    Ok(SdoRequest::InitiateUpload { index: 0x1000, .. }) => {
                        u.fetch_add(1, Ordering::SeqCst);
                    }
                    Ok(SdoRequest::Abort {
                        index: 0x1000,
                        code: SdoAbortCode::Timeout,
                        ..
                    }) => {
                        a.fetch_add(1, Ordering::SeqCst);
                    }
                    _ => {}
                }
            } else if sdo_upload_of(f, 0x1000) && dropped < lost {
                dropped += 1;
                return Verdict::Drop;
            }
            Verdict::Forward
        },
    );
    (
        result,
        uploads.load(Ordering::SeqCst),
        aborts.load(Ordering::SeqCst),
    )
}

#[test]
fn an_sdo_answer_lost_is_asked_for_again_as_often_as_configured() {
    // One answer lost, one retry: the transfer aborted (0x05040000, CiA 301), asked again,
    // and the bring-up goes on.
    let (r, uploads, aborts) = bring_up_losing_answers(1, 1);
    assert!(r.is_ok(), "{r:?}");
    assert_eq!((uploads, aborts), (2, 1));
    // No retry, or more answers lost than retries: the timeout names the object.
    for (lost, retries) in [(1, 0), (2, 1)] {
        let (r, uploads, aborts) = bring_up_losing_answers(lost, retries);
        let e = r.unwrap_err();
        let text = e.to_string();
        assert!(
            text.contains("0x1000:00 (device type)")
                && text.contains("did not answer within 100ms"),
            "{text}"
        );
        assert_eq!((uploads, aborts), (retries + 1, retries + 1), "{text}");
    }
}

/// A drive slow to answer its first SDO request (ros_canopen#347: a read failing only on
/// the first init) answers the daemon's retry as well, so one of its two answers comes
/// when the daemon is on to the next object: a stale answer, which must not fail that
/// transfer. Here the first answer to 0x1000 is held until the daemon asks for 0x1018:01.
#[test]
fn a_stale_answer_to_a_retried_read_does_not_fail_the_next_one() {
    let mut held: Option<CanFrame> = None;
    let mut first = true;
    let mut delivered = false;
    let delivered_seen = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let seen = std::sync::Arc::clone(&delivered_seen);
    let info = bring_up_of(
        &load("paper-exp2.toml"),
        true,
        |b| {
            b.sdo_timeout = Duration::from_millis(100);
            b.sdo_retries = 1;
        },
        move |from, f| {
            if from == From::Drive && sdo_upload_of(f, 0x1000) && std::mem::take(&mut first) {
                held = Some(*f);
                return Verdict::Drop;
            }
            if from == From::Master
                && !delivered
                && matches!(
                    SdoRequest::decode(f, 0x601),
                    Ok(SdoRequest::InitiateUpload {
                        index: 0x1018,
                        sub: 1
                    })
                )
                && let Some(stale) = held.take()
            {
                delivered = true;
                seen.store(true, std::sync::atomic::Ordering::SeqCst);
                return Verdict::ForwardThenBoth(vec![stale]);
            }
            Verdict::Forward
        },
    );
    assert!(delivered_seen.load(std::sync::atomic::Ordering::SeqCst));
    let info = info.unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(info.identity[0], Some(0));
}

#[test]
fn a_drive_that_refuses_a_change_of_bit_30_is_remapped_keeping_it() {
    let mut cfg = load("paper-exp2.toml");
    cfg.emulator.quirks.tpdo_rtr_bit_fixed = true;
    let info = bring_up_of(&cfg, true, |_| {}, forward).unwrap();
    assert!(
        info.plan
            .writes
            .iter()
            .any(|w| w.index == 0x1800 && w.sub == 1)
    );
    // A master that clears bit 30 in its writes is refused by such a drive, the object
    // named.
    let e = bring_up_of(
        &cfg,
        true,
        |_| {},
        |from, f| {
            if from == From::Master
                && let Ok(SdoRequest::InitiateDownload {
                    index: 0x1800,
                    sub: 1,
                    data,
                }) = SdoRequest::decode(f, 0x601)
            {
                let b: [u8; 4] = data.expedited_bytes().unwrap().try_into().unwrap();
                let cleared = (u32::from_le_bytes(b) & !(1 << 30)).to_le_bytes();
                return Verdict::Replace(
                    SdoRequest::InitiateDownload {
                        index: 0x1800,
                        sub: 1,
                        data: InitiateData::expedited(&cleared).unwrap(),
                    }
                    .encode(0x601),
                );
            }
            Verdict::Forward
        },
    )
    .unwrap_err();
    let text = e.to_string();
    assert!(
        text.contains("0x1800:01") && text.contains("invalid value for parameter"),
        "{text}"
    );
}

#[test]
fn a_drive_slow_to_change_mode_is_waited_for_and_one_that_never_does_is_named() {
    let mut cfg = load("paper-exp2.toml");
    cfg.emulator.quirks.mode_switch_ms = 400;
    let info = bring_up_of(
        &cfg,
        true,
        |b| b.mode_timeout = Duration::from_secs(5),
        forward,
    )
    .unwrap();
    assert!(info.plan.usable());

    // Awaited for less than the drive takes: the error names the node, the object, what it
    // shows and how long it was awaited.
    let e = bring_up_of(
        &cfg,
        true,
        |b| b.mode_timeout = Duration::from_millis(150),
        forward,
    )
    .unwrap_err();
    let BringUpError::ModeNotConfirmed {
        display, waited, ..
    } = &e
    else {
        panic!("{e}")
    };
    assert_eq!(*display, 0, "{e}");
    assert!(*waited >= Duration::from_millis(150), "{e}");
    let text = e.to_string();
    assert!(
        text.starts_with("node 1 did not confirm cyclic synchronous torque within")
            && text.contains("0x6061 (modes of operation display) = 0 (no mode)"),
        "{text}"
    );
}

#[test]
fn a_drive_left_with_halt_set_has_it_cleared_before_its_mode_is_set() {
    use plant_emulator::emulator_config::{ObjectValue, UnderHalt};
    for under_halt in [UnderHalt::Ignored, UnderHalt::Refused] {
        let mut cfg = load("paper-exp2.toml");
        cfg.emulator.quirks.mode_change_under_halt = under_halt;
        cfg.emulator
            .values
            .insert("0x6040".into(), ObjectValue::Integer(0x0100));
        let downloads = Downloads::default();
        let info = bring_up_of(&cfg, true, |_| {}, downloads_into(&downloads))
            .unwrap_or_else(|e| panic!("{under_halt:?}: {e}"));
        let clear = info
            .plan
            .writes
            .iter()
            .find(|w| w.index == 0x6040)
            .unwrap_or_else(|| panic!("{under_halt:?}: no halt cleared in {:?}", info.plan.writes));
        assert!(clear.why.contains("0x0100 has bit 8 set"), "{}", clear.why);
        // Halt cleared, then the mode: the first controlword is 0, before 0x6060.
        let sent = downloads.lock().unwrap().clone();
        let at = |index| sent.iter().position(|(i, _)| *i == index).unwrap();
        assert_eq!(sent[at(0x6040)].1, [0, 0], "{under_halt:?}");
        assert!(at(0x6040) < at(0x6060), "{under_halt:?}: {sent:02X?}");
    }

    // A controlword without halt: nothing written before the mode.
    let downloads = Downloads::default();
    let info = bring_up_of(
        &load("paper-exp2.toml"),
        true,
        |_| {},
        downloads_into(&downloads),
    )
    .unwrap();
    assert!(info.plan.writes.iter().all(|w| w.index != 0x6040));
    let sent = downloads.lock().unwrap().clone();
    let at = |index| sent.iter().position(|(i, _)| *i == index).unwrap();
    assert!(at(0x6060) < at(0x6040), "{sent:02X?}");
}

fn sdo_upload_of(f: &CanFrame, index: u16) -> bool {
    f.standard_id() == Some(0x581)
        && matches!(SdoResponse::decode(f, 0x581), Ok(SdoResponse::InitiateUpload { index: i, .. }) if i == index)
}

fn sdo_download_to(f: &CanFrame, index: u16) -> bool {
    f.standard_id() == Some(0x601)
        && matches!(SdoRequest::decode(f, 0x601), Ok(SdoRequest::InitiateDownload { index: i, .. }) if i == index)
}

fn upload_response(index: u16, value: u32) -> CanFrame {
    SdoResponse::InitiateUpload {
        index,
        sub: 0,
        data: InitiateData::expedited(&value.to_le_bytes()).unwrap(),
    }
    .encode(0x581)
}

#[test]
fn bring_up_reaches_operation_enabled() {
    let info = bring_up(true, forward).unwrap();
    assert_eq!(info.device_type, 0x0002_0192);
    assert_eq!(info.plan.scaling.rated_torque_nm, 10.0);
    assert!(info.plan.fallbacks.is_empty(), "{:?}", info.plan.fallbacks);
}

#[test]
fn bring_up_failures_name_the_step() {
    let e = bring_up(false, forward).unwrap_err();
    assert!(matches!(e, BringUpError::NoBootUp { .. }), "{e}");
    assert!(e.to_string().contains("node 1 did not answer"), "{e}");

    let e = bring_up(true, |from, f| {
        if from == From::Drive && sdo_upload_of(f, 0x1000) {
            Verdict::Replace(upload_response(0x1000, 0x0000_0191))
        } else {
            Verdict::Forward
        }
    })
    .unwrap_err();
    assert!(
        matches!(e, BringUpError::NotCia402 { value: 0x191, .. }),
        "{e}"
    );
    assert!(e.to_string().contains("0x00000191"), "{e}");

    let e = bring_up(true, |from, f| {
        if from == From::Drive && sdo_upload_of(f, 0x6502) {
            Verdict::Replace(upload_response(0x6502, 0x80))
        } else {
            Verdict::Forward
        }
    })
    .unwrap_err();
    assert!(
        matches!(e, BringUpError::CstNotSupported { value: 0x80, .. }),
        "{e}"
    );

    let abort = SdoResponse::Abort {
        index: 0x6060,
        sub: 0,
        code: SdoAbortCode::InvalidValue,
    }
    .encode(0x581);
    let e = bring_up(true, move |from, f| {
        if from == From::Master && sdo_download_to(f, 0x6060) {
            Verdict::Reply(abort)
        } else {
            Verdict::Forward
        }
    })
    .unwrap_err();
    let text = e.to_string();
    assert!(
        text.contains("0x6060:00 (modes of operation)")
            && text.contains(" = 10:")
            && text.contains("invalid value for parameter"),
        "{text}"
    );

    // The statusword of 4 bytes where it has 2, at the bring-up's first look at it: named,
    // not read as some state.
    let mut first = true;
    let e = bring_up(true, move |from, f| {
        if from == From::Drive && sdo_upload_of(f, 0x6041) && std::mem::take(&mut first) {
            Verdict::Replace(upload_response(0x6041, 0x0000_0240))
        } else {
            Verdict::Forward
        }
    })
    .unwrap_err();
    assert_eq!(
        e.to_string(),
        "0x6041:00 (statusword): 4 bytes read, expected 2"
    );

    // The drive never sees the controlword, though the write is acknowledged: the
    // transition to operation enabled times out.
    let ack = SdoResponse::InitiateDownload {
        index: 0x6040,
        sub: 0,
    }
    .encode(0x581);
    let e = bring_up(true, move |from, f| {
        if from == From::Master && sdo_download_to(f, 0x6040) {
            Verdict::Reply(ack)
        } else {
            Verdict::Forward
        }
    })
    .unwrap_err();
    assert!(
        matches!(&e, BringUpError::Transition { state, .. } if state == "switch on disabled"),
        "{e}"
    );
}

/// What the daemon sent the drive during a bring-up: controlwords, NMT commands, and the
/// values it wrote to 0x1016:01 (the drive's watch of its heartbeat), each in order.
#[derive(Clone, Default)]
struct Sent {
    controlwords: Vec<u16>,
    nmt: Vec<u8>,
    watch: Vec<u32>,
}

/// A bring-up against the emulator asked to stop once `when` has seen a frame of the
/// daemon's (with no drive: from the start); returns its result and what it sent.
fn bring_up_stopped_when(
    with_drive: bool,
    when: impl Fn(&CanFrame) -> bool + Send + 'static,
) -> (Result<master::DriveInfo, BringUpError>, Sent) {
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::{Arc, Mutex};
    let cfg = load("paper-exp2.toml");
    let (master_bus, drive_bus) = (InProcBus::new("master"), InProcBus::new("drive"));
    let seen = Arc::new(AtomicBool::new(!with_drive));
    let sent = Arc::new(Mutex::new(Sent::default()));
    let (rule_seen, rule_sent) = (Arc::clone(&seen), Arc::clone(&sent));
    let _proxy = Proxy::spawn(&master_bus, &drive_bus, move |from, f| {
        if from == From::Master {
            let mut sent = rule_sent.lock().unwrap();
            sent.controlwords.extend(controlword_written(f));
            if f.standard_id() == Some(0) {
                sent.nmt.push(f.data()[0]);
            }
            if let Ok(SdoRequest::InitiateDownload {
                index: 0x1016,
                sub: 1,
                data,
            }) = SdoRequest::decode(f, 0x601)
            {
                let b = data.expedited_bytes().unwrap();
                sent.watch.push(u32::from_le_bytes(b.try_into().unwrap()));
            }
            if when(f) {
                rule_seen.store(true, Ordering::SeqCst);
            }
        }
        Verdict::Forward
    });
    let mut async_bus = AsyncBus::new(Box::new(master_bus.endpoint())).unwrap();
    let rt = runtime();
    let emu =
        with_drive.then(|| InProcEmulator::spawn(&drive_bus, &emulator_file(&cfg), None).unwrap());
    let stop = || seen.load(Ordering::SeqCst).then_some(StopCause::Sigint);
    let result = rt.block_on(master::bring_up_until(
        &mut async_bus,
        &bring(&cfg, 300),
        &stop,
    ));
    drop(emu);
    let sent = sent.lock().unwrap().clone();
    (result, sent)
}

#[test]
fn a_stopped_bring_up_goes_no_further_and_leaves_the_drive_disabled() {
    use hil_daemon::master::{Left, Stage};
    const ENTER_PRE_OPERATIONAL: u8 = 0x80;
    const START: u8 = 0x01;
    let switched_off = |left: &Left| {
        matches!(
            left,
            Left::Disabled {
                state: State::SwitchOnDisabled,
                ..
            }
        )
    };
    let interrupted = |r: Result<master::DriveInfo, BringUpError>| match r {
        Err(BringUpError::Interrupted(i)) => i,
        other => panic!("not interrupted: {other:?}"),
    };

    // Waiting for a drive that is not there: nothing sent to it, not even the reset of
    // its communication that ends the first wait.
    let (
        r,
        Sent {
            controlwords: cw,
            nmt,
            watch,
        },
    ) = bring_up_stopped_when(false, |_| false);
    let i = interrupted(r);
    assert_eq!((i.stage, &i.left), (Stage::Waiting, &Left::Untouched));
    assert!(i.in_order());
    assert!(
        cw.is_empty() && nmt.is_empty() && watch.is_empty(),
        "{nmt:?}"
    );
    assert_eq!(
        i.to_string(),
        "stopped by sigint during the bring-up, while waiting for the drive's boot-up or heartbeat: no SDO was sent to it, and it was neither configured nor enabled"
    );

    // Configuring (its first PDO write): not started, and no controlword needed: it is
    // read back in switch on disabled.
    let (
        r,
        Sent {
            controlwords: cw,
            nmt,
            watch,
        },
    ) = bring_up_stopped_when(true, |f| sdo_download_to(f, 0x1400));
    let i = interrupted(r);
    assert_eq!(i.stage, Stage::Configuring);
    assert!(switched_off(&i.left), "{i}");
    assert!(cw.is_empty(), "{cw:04X?}");
    assert_eq!(nmt, [ENTER_PRE_OPERATIONAL]);
    assert!(
        watch.is_empty(),
        "not yet set to watch the daemon: {watch:X?}"
    );

    // Enabling, once the enable operation was written: quick stop, then switch on
    // disabled, confirmed.
    let (
        r,
        Sent {
            controlwords: cw,
            nmt,
            watch,
        },
    ) = bring_up_stopped_when(true, |f| controlword_written(f) == Some(0x000F));
    let i = interrupted(r);
    assert_eq!(i.stage, Stage::Enabling);
    assert!(switched_off(&i.left), "{i}");
    assert_eq!(nmt, [ENTER_PRE_OPERATIONAL, START]);
    // Set to watch the daemon's heartbeat, then released once confirmed disabled: the
    // heartbeat ends with the command.
    assert_eq!(watch.len(), 2, "{watch:X?}");
    assert_ne!(watch[0], 0);
    assert_eq!(watch[1], 0);
    let enabled_at = cw.iter().position(|&c| c == 0x000F).unwrap();
    assert_eq!(cw[enabled_at + 1], 0x0002, "quick stop first: {cw:04X?}");
    assert!(
        cw[enabled_at + 1..]
            .iter()
            .all(|&c| c == 0x0002 || c == 0x0000),
        "{cw:04X?}"
    );
    assert!(
        i.to_string().contains("brought down to switch on disabled"),
        "{i}"
    );
}

#[test]
fn a_bring_up_that_fails_while_enabling_leaves_the_drive_disabled() {
    // Once the drive is operation enabled, its statusword reads say "switched on", until
    // the daemon writes disable voltage: the enable goes through, its confirmation never
    // comes.
    let cfg = load("paper-exp2.toml");
    let (master_bus, drive_bus) = (InProcBus::new("master"), InProcBus::new("drive"));
    let (mut enabled, mut disabled) = (false, false);
    let _proxy = Proxy::spawn(&master_bus, &drive_bus, move |from, f| {
        if from == From::Master && controlword_written(f) == Some(0x0000) {
            disabled = true;
        }
        if from == From::Drive && sdo_upload_of(f, 0x6041) && !disabled {
            enabled |= State::from_statusword(u16::from_le_bytes([f.data()[4], f.data()[5]]))
                == Some(State::OperationEnabled);
            if enabled {
                return Verdict::Replace(
                    SdoResponse::InitiateUpload {
                        index: 0x6041,
                        sub: 0,
                        data: InitiateData::expedited(&0x0233u16.to_le_bytes()).unwrap(),
                    }
                    .encode(0x581),
                );
            }
        }
        Verdict::Forward
    });
    let mut async_bus = AsyncBus::new(Box::new(master_bus.endpoint())).unwrap();
    let rt = runtime();
    let emu = InProcEmulator::spawn(&drive_bus, &emulator_file(&cfg), None).unwrap();
    let e = rt
        .block_on(master::bring_up(&mut async_bus, &bring(&cfg, 300)))
        .unwrap_err();
    assert!(
        matches!(&e, BringUpError::Transition { state, .. } if state == "switched on"),
        "{e}"
    );
    // The drive itself, asked on its own side of the proxy: disabled, where it was left
    // operation enabled, and no longer watching the daemon's heartbeat.
    let mut beside = AsyncBus::new(Box::new(drive_bus.endpoint())).unwrap();
    let (sw, watch) = rt.block_on(async {
        let node = NodeId::new(1).unwrap();
        let mut sdo = master::Sdo::new(&mut beside, node, Duration::from_millis(300));
        let sw = sdo.read_uint(0x6041, 0, 2).await.unwrap() as u16;
        (sw, sdo.read_uint(0x1016, 1, 4).await.unwrap())
    });
    assert_eq!(
        State::from_statusword(sw),
        Some(State::SwitchOnDisabled),
        "0x{sw:04X}"
    );
    assert_eq!(watch, 0);
    drop((async_bus, beside));
    emu.stop().unwrap();
}

/// A bring-up of a drive that another master enabled in CST and left so; with
/// `stop_at_quick_stop`, asked to stop as its bring-down begins. Returns its result and
/// every (object, controlword) the daemon wrote by SDO, in order.
fn bring_up_of_a_drive_left_enabled(
    stop_at_quick_stop: bool,
) -> (Result<master::DriveInfo, BringUpError>, Vec<(u16, u16)>) {
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::{Arc, Mutex};
    let cfg = load("paper-exp2.toml");
    let (master_bus, drive_bus) = (InProcBus::new("master"), InProcBus::new("drive"));
    let written = Arc::new(Mutex::new(Vec::new()));
    let stopped = Arc::new(AtomicBool::new(false));
    let (seen, rule_stopped) = (Arc::clone(&written), Arc::clone(&stopped));
    let _proxy = Proxy::spawn(&master_bus, &drive_bus, move |from, f| {
        if from == From::Master
            && let Ok(SdoRequest::InitiateDownload { index, .. }) = SdoRequest::decode(f, 0x601)
        {
            let cw = controlword_written(f).unwrap_or(0);
            seen.lock().unwrap().push((index, cw));
            if stop_at_quick_stop && (index, cw) == (0x6040, 0x0002) {
                rule_stopped.store(true, Ordering::SeqCst);
            }
        }
        Verdict::Forward
    });
    let rt = runtime();
    let emu = InProcEmulator::spawn(&drive_bus, &emulator_file(&cfg), None).unwrap();
    // Another master, beside the drive, set its heartbeat, enabled it in CST and went away.
    let node = NodeId::new(1).unwrap();
    // What the proxy passes to the daemon's side, heard from before the other master
    // begins: its last exchange must be through before the daemon listens, or a loaded
    // host's proxy hands the daemon that master's last requests.
    let daemon_side = master_bus.endpoint();
    let mut other = AsyncBus::new(Box::new(drive_bus.endpoint())).unwrap();
    let sw = rt.block_on(async {
        let mut sdo = master::Sdo::new(&mut other, node, Duration::from_millis(300));
        sdo.write(0x1017, 0, &can_protocol::od::Value::U16(50))
            .await
            .unwrap();
        sdo.write(0x6060, 0, &can_protocol::od::Value::I8(10))
            .await
            .unwrap();
        for cw in [0x0006u16, 0x0007, 0x000F] {
            sdo.write(0x6040, 0, &can_protocol::od::Value::U16(cw))
                .await
                .unwrap();
        }
        sdo.read_uint(0x6041, 0, 2).await.unwrap() as u16
    });
    assert_eq!(State::from_statusword(sw), Some(State::OperationEnabled));
    drop(other);
    // The drive's answer to the statusword read, its last frame, on the daemon's side:
    // the proxy forwards the drive's side in order, so every request before it is too.
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let r = daemon_side
            .read_frame_deadline(deadline)
            .unwrap()
            .expect("the other master's last exchange through the proxy within 10 s");
        if sdo_upload_of(&r.frame, 0x6041) {
            break;
        }
    }
    drop(daemon_side);
    // The daemon, from here: it hears the drive's heartbeat.
    let mut async_bus = AsyncBus::new(Box::new(master_bus.endpoint())).unwrap();
    let stop = || stopped.load(Ordering::SeqCst).then_some(StopCause::Sigint);
    let r = rt.block_on(master::bring_up_until(
        &mut async_bus,
        &bring(&cfg, 300),
        &stop,
    ));
    drop(async_bus);
    emu.stop().unwrap();
    let written = written.lock().unwrap().clone();
    (r, written)
}

#[test]
fn a_drive_left_enabled_is_brought_down_before_it_is_configured() {
    let (r, written) = bring_up_of_a_drive_left_enabled(false);
    r.unwrap();
    // Quick stop, then disable voltage, before the first write of its configuration.
    assert_eq!(
        written[..2],
        [(0x6040, 0x0002), (0x6040, 0x0000)],
        "{written:04X?}"
    );
    assert!(
        written[2..].iter().position(|w| w.0 == 0x6040)
            > written[2..].iter().position(|w| w.0 == 0x6071),
        "configured before it is enabled again: {written:04X?}"
    );
    // A Ctrl-C as its bring-down begins: the bring-down is finished, then the bring-up
    // stops, nothing of the drive configured.
    let (r, written) = bring_up_of_a_drive_left_enabled(true);
    let Err(BringUpError::Interrupted(i)) = r else {
        panic!("not interrupted: {r:?}");
    };
    assert_eq!(i.stage, master::Stage::Configuring);
    assert!(
        matches!(
            i.left,
            master::Left::Disabled {
                state: State::SwitchOnDisabled,
                ..
            }
        ),
        "{i}"
    );
    assert_eq!(
        written,
        [(0x6040, 0x0002), (0x6040, 0x0000)],
        "{written:04X?}"
    );
}

#[test]
fn probe_shows_which_masters_the_drive_watches() {
    let cfg = load("paper-exp2.toml");
    let bus = InProcBus::new("bus");
    let mut async_bus = AsyncBus::new(Box::new(bus.endpoint())).unwrap();
    let emu = InProcEmulator::spawn(&bus, &emulator_file(&cfg), None).unwrap();
    let rt = runtime();
    let node = NodeId::new(1).unwrap();
    let probe = |b: &mut AsyncBus| {
        let wait = Duration::from_millis(300);
        rt.block_on(hil_daemon::probe::probe(b, node, Duration::ZERO, wait))
            .unwrap()
    };
    // As it boots: watching nobody.
    let before = probe(&mut async_bus);
    assert!(before.watches.is_empty(), "{:?}", before.watches);
    assert!(hil_daemon::probe::render(&before).contains("watches 0x1016     no heartbeat"));
    // A bring-up sets it to watch the daemon (node 127) at three of its heartbeats.
    rt.block_on(master::bring_up(&mut async_bus, &bring(&cfg, 300)))
        .unwrap();
    let after = probe(&mut async_bus);
    let w = &after.watches;
    assert_eq!(w.len(), 1, "{w:?}");
    assert_eq!((w[0].sub, w[0].node, w[0].timeout_ms), (1, 127, 150));
    assert_eq!(after.heartbeat_ms, Some(50));
    assert!(
        hil_daemon::probe::render(&after).contains("node 127 within 150 ms (sub 1)"),
        "{}",
        hil_daemon::probe::render(&after)
    );
    drop(async_bus);
    emu.stop().unwrap();
}

#[test]
fn bring_up_resets_a_faulted_drive_first() {
    let cfg = load("paper-exp2.toml");
    let bus = InProcBus::new("bus");
    let emu = InProcEmulator::spawn(&bus, &emulator_file(&cfg), None).unwrap();
    let mut async_bus = AsyncBus::new(Box::new(bus.endpoint())).unwrap();
    let rt = runtime();
    rt.block_on(master::bring_up(&mut async_bus, &bring(&cfg, 300)))
        .unwrap();
    // An RPDO of the wrong length: the drive faults (EMCY 0x8210).
    let poke = bus.endpoint();
    can_protocol::bus::Bus::write_frame(&poke, &CanFrame::standard(0x201, &[0x0F])).unwrap();
    let emcy = rt.block_on(async {
        loop {
            let r = async_bus.read_frame().await.unwrap();
            if let Ok(e) = Emcy::decode(&r.frame) {
                break e;
            }
        }
    });
    assert_eq!(emcy.error_code, 0x8210);
    // A second bring-up finds it in fault, resets it and enables it.
    rt.block_on(master::bring_up(&mut async_bus, &bring(&cfg, 300)))
        .unwrap();
    drop(async_bus);
    emu.stop().unwrap();
}

#[test]
fn experiment_1_hunts_in_a_stick_slip_limit_cycle_as_the_paper_says() {
    // The paper (section 4, Fig. 2): designed for BM-high, "the limit cycle appears". Here
    // it is stick-slip hunting around the target: the integrator ramps the torque to F_S,
    // the motor breaks away, overshoots across the gap and sticks again, about every 17 s,
    // so it takes a minute to see two periods.
    let dir = Scratch::new("daemon-exp1-hunting");
    let mut cfg = load("paper-exp1.toml");
    cfg.run.duration_s = 60.0;
    let mcap = dir.join("exp1.mcap");
    let r = run_through(&cfg, &mcap, forward);
    assert_safe(&r, StopCause::Duration);
    let bytes = std::fs::read(&mcap).unwrap();
    let back = hil_workbench::analyze::read("exp1", &bytes).unwrap();
    let a = hil_workbench::analyze::analyze(
        ("exp1", &back),
        None,
        hil_workbench::analyze::Options::default(),
    )
    .unwrap();
    let l = a.limit_cycle.expect("a limit cycle");
    assert_eq!(l.kind, "stick-slip");
    // Same-phase sticks about 17 s apart (the half-period average said 12.8 s).
    assert!(l.periods_seen >= 2, "{l:?}");
    assert!((15.0..20.0).contains(&l.period_s.unwrap()), "{l:?}");
    assert!((0.01..0.06).contains(&l.amplitude_rad), "{l:?}");
    assert_eq!(a.settling_time_s, None, "it never settles into 2 %");
}

/// The log times of the messages on `topic` whose JSON contains `needle`.
fn times_of(back: &hil_log::ReadBack, topic: &str, needle: &str) -> Vec<u64> {
    back.messages
        .iter()
        .filter(|(t, _, j)| t == topic && j.contains(needle))
        .map(|(_, at, _)| *at)
        .collect()
}

/// The daemon's `/daemon/can/tx` frames with this COB-ID and the log times of the
/// `/daemon/can/rx` frames with that one, from its MCAP.
fn tx_and_rx_times(mcap: &Path, tx_id: &str, rx_text: &str) -> (Vec<u64>, Vec<u64>) {
    let back = read_messages(&std::fs::read(mcap).unwrap()).unwrap();
    assert!(!back.truncated, "{} is complete", mcap.display());
    (
        times_of(&back, "/daemon/can/tx", &format!("\"text\":\"{tx_id}#")),
        times_of(&back, "/daemon/can/rx", &format!("\"text\":\"{rx_text}\"")),
    )
}

#[test]
fn a_drive_power_cycled_mid_run_stops_the_run_and_gets_no_setpoint() {
    let dir = Scratch::new("daemon-power-cycle");
    let mut cfg = load("paper-exp2.toml");
    cfg.run.duration_s = 600.0;
    cfg.emulator.faults.power_cycle_at_sync = 1500;
    let mcap = dir.join("p.mcap");
    let master_bus = InProcBus::new("bench");
    // The daemon's endpoints first: the test counts the drive's first boot-up message in
    // the cycle side's log, which a boot-up between the two endpoints' opening would miss.
    let endpoints = daemon_endpoints(&master_bus);
    let emu = InProcEmulator::spawn(&master_bus, &emulator_file(&cfg), None).unwrap();
    let r = run_daemon_with(endpoints, &cfg, &mcap);
    emu.stop().unwrap();
    assert_eq!(r.stop_cause, StopCause::DriveRebooted, "{r:#?}");
    // The PDOs stopped with the reboot: the final state is the drive's own word, by SDO.
    assert_eq!(r.final_state_from, "sdo", "{r:#?}");
    assert_eq!(r.final_state, Some(State::SwitchOnDisabled));
    assert!(r.stop_confirmed, "a rebooted drive produces no torque");
    assert_eq!(r.exit_code, 1);
    assert!((1490..=1500).contains(&r.cycles), "{}", r.cycles);
    // No RPDO went out after its boot-up message arrived.
    // Two boot-up messages: the one before the bring-up (logged with the bring-up's
    // traffic) and the reboot's.
    let (rpdos, boot) = tx_and_rx_times(&mcap, "201", "701#00");
    assert_eq!(
        boot.len(),
        2,
        "the first boot-up and the reboot's: boot-ups at {boot:?}, {} RPDOs from {:?} to \
         {:?}, {} cycles",
        rpdos.len(),
        rpdos.first(),
        rpdos.last(),
        r.cycles
    );
    assert!(rpdos.len() >= 1400);
    assert!(
        rpdos.iter().all(|t| *t > boot[0]),
        "no RPDO before the first boot-up"
    );
    let after = rpdos.iter().filter(|t| **t > boot[1]).count();
    assert_eq!(after, 0, "{after} RPDOs after the boot-up");
    cycles(&mcap);
}

/// A run through the proxy in which a third node puts `frame` on the bus, where both the
/// drive and the daemon hear it, after the drive's 400th TPDO1.
fn run_with_third_node(cfg: &Config, mcap: &Path, frame: CanFrame) -> RunReport {
    let mut tpdos = 0;
    run_through(cfg, mcap, move |from, f| {
        if from == From::Drive && f.standard_id() == Some(0x181) {
            tpdos += 1;
            if tpdos == 400 {
                return Verdict::ForwardThenBoth(vec![frame]);
            }
        }
        Verdict::Forward
    })
}

#[test]
fn an_nmt_command_from_another_master_stops_the_run() {
    for (command, cs, state) in [
        ("enter pre-operational", 0x80u8, Some(State::Fault)),
        ("stop", 0x02, Some(State::OperationEnabled)),
    ] {
        let dir = Scratch::new("daemon-foreign-nmt");
        let mut cfg = load("paper-exp2.toml");
        cfg.run.duration_s = 600.0;
        cfg.limits.sdo_timeout_ms = 100;
        cfg.limits.sdo_retries = 0;
        let mcap = dir.join("n.mcap");
        let r = run_with_third_node(&cfg, &mcap, CanFrame::standard(0x000, &[cs, 0x01]));
        assert_eq!(r.stop_cause, StopCause::ForeignNmt, "{command}: {r:#?}");
        assert_eq!(r.final_state, state, "{command}: {r:#?}");
        if cs == 0x80 {
            // Pre-operational: it left operation with torque on and faulted; SDO answers.
            assert_eq!(r.final_state_from, "sdo");
            assert!(r.stop_confirmed);
        } else {
            // Stopped: no PDO, no SDO; the state stays its last TPDO's, and says so.
            assert_eq!(r.final_state_from, "tpdo");
            assert!(!r.stop_confirmed);
            // Not known to be disabled: it keeps its watch of the daemon, and its reaction.
            assert!(!r.drive.released);
        }
        let back = read_messages(&std::fs::read(&mcap).unwrap()).unwrap();
        assert!(
            back.messages
                .iter()
                .any(|(t, _, j)| t == "/drive/state" && j.contains("ForeignNmt")),
            "{command}: logged"
        );
        cycles(&mcap);
    }
}

#[test]
fn a_setpoint_from_another_master_stops_the_run_safely() {
    let dir = Scratch::new("daemon-foreign-rpdo");
    let mut cfg = load("paper-exp2.toml");
    cfg.run.duration_s = 600.0;
    // Node 1's RPDO1 from a third node: controlword 0x000F, torque +100 permille.
    let rpdo = CanFrame::standard(0x201, &[0x0F, 0x00, 0x64, 0x00]);
    let mcap = dir.join("r.mcap");
    let r = run_with_third_node(&cfg, &mcap, rpdo);
    // The drive is still this run's (its state, its NMT state): the usual safe stop.
    assert_safe(&r, StopCause::ForeignSetpoint);
    assert_eq!(r.exit_code, 1);
    // Within a cycle of the frame: seen before the next setpoint goes out.
    assert!((399..=401).contains(&r.cycles), "{}", r.cycles);
    let back = read_messages(&std::fs::read(&mcap).unwrap()).unwrap();
    let logged: Vec<_> = back
        .messages
        .iter()
        .filter(|(t, _, j)| t == "/drive/state" && j.contains("ForeignRpdo"))
        .collect();
    assert_eq!(logged.len(), 1, "logged once: {logged:?}");
    assert!(logged[0].2.contains("\"cob_id\":513"), "{logged:?}");
    assert!(
        back.messages
            .iter()
            .any(|(t, _, j)| t == "/daemon/can/rx" && j.contains("201#0F006400")),
        "the frame itself"
    );
    cycles(&mcap);
}

#[test]
fn another_masters_sdo_writes_are_logged_and_its_setpoint_writes_stop_the_run_safely() {
    // From a third node, after 400 cycles: a write of an object the run does not set
    // (0x2000:01, which the drive does not have: it answers with an abort), and a shutdown
    // written to the controlword, which the drive takes at once.
    for (write, bytes, index, sub) in [
        (
            "0x2000:01",
            [0x23u8, 0x00, 0x20, 0x01, 0x01, 0x00, 0x00, 0x00],
            0x2000,
            1,
        ),
        (
            "0x6040:00",
            [0x2B, 0x40, 0x60, 0x00, 0x06, 0x00, 0x00, 0x00],
            0x6040,
            0,
        ),
    ] {
        let setpoint = index == 0x6040;
        let dir = Scratch::new("daemon-foreign-sdo");
        let mut cfg = load("paper-exp2.toml");
        cfg.run.duration_s = if setpoint { 600.0 } else { 1.0 };
        let mcap = dir.join("s.mcap");
        let r = run_with_third_node(&cfg, &mcap, CanFrame::standard(0x601, &bytes));
        let back = read_messages(&std::fs::read(&mcap).unwrap()).unwrap();
        let logged: Vec<_> = back
            .messages
            .iter()
            .filter(|(t, _, j)| t == "/drive/state" && j.contains("ForeignSdoWrite"))
            .collect();
        assert_eq!(logged.len(), 1, "{write}: logged once: {logged:?}");
        assert!(
            logged[0]
                .2
                .contains(&format!("\"index\":{index},\"sub\":{sub}")),
            "{write}: {logged:?}"
        );
        if !setpoint {
            // Logged, warned of, and the run goes on to its end.
            assert_eq!(r.stop_cause, StopCause::Duration, "{write}: {r:#?}");
            assert_eq!(r.cycles, 1000);
        } else {
            assert_safe(&r, StopCause::ForeignSetpoint);
            assert!((399..=401).contains(&r.cycles), "{}", r.cycles);
            // The other master shut the drive down: the safe stop never enables it again
            // (no controlword 0x000F after the write).
            // The last shutdown heard: the bring-up's own came first (the cycle's socket
            // heard the bring-up's SDO exchange, and logs it as history).
            let shutdown = "\"text\":\"601#2B40600006000000\"";
            let written = *times_of(&back, "/daemon/can/rx", shutdown)
                .last()
                .expect("the other master's write");
            let enables = times_of(&back, "/daemon/can/tx", "\"text\":\"201#0F00");
            let before = enables.iter().filter(|t| **t < written).count();
            assert!(before >= 390, "{before} setpoints before the write");
            let late = enables.len() - before;
            assert_eq!(
                late, 0,
                "{late} RPDOs with controlword 0x000F after the shutdown"
            );
        }
        cycles(&mcap);
    }
}

#[test]
fn a_second_sync_producer_stops_the_run() {
    let dir = Scratch::new("daemon-second-sync");
    let mut cfg = load("paper-exp2.toml");
    cfg.run.duration_s = 600.0;
    let r = run_with_sync_source(&cfg, &dir.join("s.mcap"), true);
    assert_safe(&r, StopCause::SecondSyncProducer);
    cycles(&dir.join("s.mcap"));
}

/// The cycle's endpoint with a transmit queue that is full (ENOBUFS) for SYNCs number
/// `from .. from + len` and everything written while it is.
struct Choking {
    inner: Box<dyn can_protocol::bus::Bus>,
    syncs: std::sync::atomic::AtomicU64,
    from: u64,
    len: u64,
}

impl can_protocol::bus::Bus for Choking {
    fn name(&self) -> &str {
        "choking"
    }
    fn write_frame(&self, frame: &CanFrame) -> Result<(), can_protocol::bus::BusError> {
        use std::sync::atomic::Ordering::Relaxed;
        let n = if frame.standard_id() == Some(0x080) {
            self.syncs.fetch_add(1, Relaxed) + 1
        } else {
            self.syncs.load(Relaxed)
        };
        if n >= self.from && n < self.from + self.len {
            return Err(can_protocol::bus::BusError::QueueFull {
                iface: "choking".into(),
            });
        }
        self.inner.write_frame(frame)
    }
    fn read_frame_deadline(
        &self,
        deadline: std::time::Instant,
    ) -> Result<Option<can_protocol::bus::Received>, can_protocol::bus::BusError> {
        self.inner.read_frame_deadline(deadline)
    }
    fn set_filters(
        &self,
        filters: &[can_protocol::bus::CanFilter],
    ) -> Result<(), can_protocol::bus::BusError> {
        self.inner.set_filters(filters)
    }
    fn open_sibling(&self) -> Result<Box<dyn can_protocol::bus::Bus>, can_protocol::bus::BusError> {
        self.inner.open_sibling()
    }
}

fn run_choking(cfg: &Config, mcap: &Path, from: u64, len: u64) -> RunReport {
    let bus = InProcBus::new("bench");
    let emu = InProcEmulator::spawn(&bus, &emulator_file(cfg), None).unwrap();
    let endpoints = Endpoints {
        tokio_side: Box::new(bus.endpoint()),
        cycle_side: Box::new(Choking {
            inner: Box::new(bus.endpoint()),
            syncs: std::sync::atomic::AtomicU64::new(0),
            from,
            len,
        }),
    };
    let o = Overrides {
        mcap: Some(mcap.to_owned()),
        json: true,
        ..Overrides::default()
    };
    let r = run::run_with(
        cfg,
        &config_path("paper-exp2.toml"),
        "",
        &o,
        Some(endpoints),
    )
    .unwrap();
    emu.stop().unwrap();
    r
}

#[test]
fn a_full_transmit_queue_drops_frames_and_stops_only_when_it_stays_full() {
    let dir = Scratch::new("daemon-enobufs");
    let mut cfg = load("paper-exp2.toml");
    cfg.run.duration_s = 1.0;
    // Three cycles without their SYNC: counted, ridden out, the run goes on to its end.
    let r = run_choking(&cfg, &dir.join("a.mcap"), 300, 3);
    assert_safe(&r, StopCause::Duration);
    assert_eq!(
        (r.tx_queue_full_cycles, r.tx_dropped_frames),
        (3, 3),
        "{r:#?}"
    );
    assert_eq!(r.cycles, 997, "the three periods passed without a cycle");
    cycles(&dir.join("a.mcap"));
    // Eight in a row (the limit is 5): stopped, and the safe stop goes through once the
    // queue drains.
    cfg.run.duration_s = 600.0;
    let r = run_choking(&cfg, &dir.join("b.mcap"), 300, 8);
    assert_safe(&r, StopCause::TxQueueFull);
    assert_eq!(r.tx_queue_full_cycles, 5, "{r:#?}");
    cycles(&dir.join("b.mcap"));
}

/// Runs the daemon; when the drive has sent `at` TPDO1s, the bus reports `errors` (CAN
/// error frames, as a controller reports them to every socket).
fn run_with_error_frames(
    cfg: &Config,
    mcap: &Path,
    at: u32,
    errors: Vec<(u32, Vec<u8>)>,
) -> RunReport {
    let (master_bus, drive_bus) = (InProcBus::new("master"), InProcBus::new("drive"));
    let emu = InProcEmulator::spawn(&drive_bus, &emulator_file(cfg), None).unwrap();
    let reporter = master_bus.clone();
    let mut tpdos = 0;
    let proxy = Proxy::spawn(&master_bus, &drive_bus, move |from, f| {
        if from == From::Drive && f.standard_id() == Some(0x181) {
            tpdos += 1;
            if tpdos == at {
                for (id, data) in &errors {
                    reporter.report_error(socketcan::CanErrorFrame::new_error(*id, data).unwrap());
                }
            }
        }
        Verdict::Forward
    });
    let report = run_daemon_on(&master_bus, cfg, mcap);
    drop(proxy);
    emu.stop().unwrap();
    report
}

#[test]
fn can_error_frames_are_counted_and_bus_off_stops_the_run() {
    let dir = Scratch::new("daemon-error-frames");
    let warning = (0x204, vec![0, 0x0C, 0, 0, 0, 0, 100, 20]);
    let passive = (0x204, vec![0, 0x30, 0, 0, 0, 0, 130, 20]);
    // Warning and passive: counted, logged, the run goes on to its end.
    let mut cfg = load("paper-exp2.toml");
    cfg.run.duration_s = 1.0;
    let r = run_with_error_frames(
        &cfg,
        &dir.join("w.mcap"),
        300,
        vec![warning.clone(), passive.clone()],
    );
    assert_safe(&r, StopCause::Duration);
    assert_eq!(
        r.can_errors.get("error_warning"),
        Some(&1),
        "{:?}",
        r.can_errors
    );
    assert_eq!(
        r.can_errors.get("error_passive"),
        Some(&1),
        "{:?}",
        r.can_errors
    );
    assert_eq!(r.error_counters_max, (130, 20));
    let back = read_messages(&std::fs::read(dir.join("w.mcap")).unwrap()).unwrap();
    assert!(
        back.messages
            .iter()
            .any(|(t, _, j)| t == "/drive/state" && j.contains("error_passive"))
    );
    // Passive with bus.stop_on_error_passive: stopped.
    cfg.run.duration_s = 600.0;
    cfg.bus.stop_on_error_passive = true;
    let r = run_with_error_frames(&cfg, &dir.join("p.mcap"), 300, vec![passive]);
    assert_safe(&r, StopCause::ErrorPassive);
    // Bus-off: stopped, whatever the config; here the "controller" keeps working, so
    // the safe stop goes through.
    cfg.bus.stop_on_error_passive = false;
    let r = run_with_error_frames(&cfg, &dir.join("b.mcap"), 300, vec![(0x040, vec![])]);
    assert_safe(&r, StopCause::BusOff);
    assert_eq!(r.can_errors.get("bus_off"), Some(&1));
    assert!((299..=301).contains(&r.cycles), "{}", r.cycles);
    let a = analysis(&dir.join("b.mcap"));
    assert_eq!(a.can_errors.get("bus_off"), Some(&1), "analyze lists them");
    cycles(&dir.join("b.mcap"));
}
