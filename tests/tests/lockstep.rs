//! `--pace lockstep`: the embedded drive on the cycle thread gives the same run as the
//! threaded `asap` pace, record for record: every `/control/cycle` record of the daemon and
//! every `/plant/sync` and `/plant/event` record of the drive, for the paper's two
//! experiments and the robust gains.
#![allow(clippy::unwrap_used)] // test code: a panic is the failure report

use std::path::Path;
use std::process::Command;

use hil_log::read_messages;
use hil_tests::{Scratch, bin_path};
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
    let dir = Scratch::new("lockstep");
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
}

#[test]
fn a_long_lockstep_run_loses_no_record() {
    // Lockstep outruns the MCAP writer: its records wait for it (60 s once dropped 30134).
    let dir = Scratch::new("lockstep-long");
    let mcap = dir.join("long.mcap");
    let r = run(&config("paper-exp1.toml"), "lockstep", "60", &mcap);
    assert_eq!(r["mcap_dropped"], 0, "{r}");
    assert_eq!(records(&mcap, &["/control/cycle"]).len(), 60_000);
    let truth = records(&dir.join("long-emulator.mcap"), &["/plant/sync"]);
    assert!(truth.len() >= 60_000, "{}", truth.len());
}

/// A 1 s run of experiment 1 in `pace` with `extra` config (a small log channel): it ends
/// by its duration with no record dropped, every cycle record and the drive's truth kept.
fn loses_nothing(tag: &str, pace: &str, extra: &str) {
    let dir = Scratch::new(tag);
    let cfg = hil_tests::config_with(&dir, "paper-exp1.toml", extra);
    let mcap = dir.join("run.mcap");
    let r = run(cfg.to_str().unwrap(), pace, "1", &mcap);
    hil_tests::assert_stop(&r, "duration");
    assert_eq!(r["mcap_dropped"], 0, "{r}");
    assert_eq!(records(&mcap, &["/control/cycle"]).len(), 1000);
    let truth = records(&dir.join("run-emulator.mcap"), &["/plant/sync"]);
    assert!(truth.len() >= 1000, "{}", truth.len());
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

/// A lockstep run's logs are on its simulated timeline, not on the host's wall clock
/// (which a 2 s run passes in milliseconds): the cycle's records one period apart (a
/// heartbeat on the bus moves a cycle's frames by its wire time), the drive's truth
/// beside them in the other file, the feedback's latency the wire model's, and the log
/// lines stamped by the wall clock in their place: the stop after the last cycle. (Every
/// 100 ms both the drive's and the master's heartbeats are on the wire in one cycle.)
#[test]
fn a_lockstep_run_s_logs_are_on_its_simulated_timeline() {
    let dir = Scratch::new("lockstep-timeline");
    let mcap = dir.join("run.mcap");
    let r = run(&config("paper-exp1.toml"), "lockstep", "2", &mcap);
    hil_tests::assert_stop(&r, "duration");
    let read = |p: &Path| read_messages(&std::fs::read(p).unwrap()).unwrap().messages;
    let (daemon, drive) = (read(&mcap), read(&dir.join("run-emulator.mcap")));
    let times = |msgs: &[(String, u64, String)], topic: &str| -> Vec<i64> {
        msgs.iter()
            .filter(|(t, _, _)| t == topic)
            .map(|&(_, ns, _)| ns as i64)
            .collect()
    };
    let period = 1_000_000i64;
    let cycles = times(&daemon, "/control/cycle");
    assert_eq!(cycles.len(), 2000);
    // A heartbeat frame is about 60 us on the wire at 1 Mbit/s; the drive's and the
    // master's fall due in the same cycle.
    for (k, w) in cycles.windows(2).enumerate() {
        assert!(
            (w[1] - w[0] - period).abs() < 130_000,
            "cycles {k} and {} are {} ns apart",
            k + 1,
            w[1] - w[0]
        );
    }
    let span = cycles[cycles.len() - 1] - cycles[0];
    assert!((span - 1999 * period).abs() < 130_000, "{span} ns");
    // The drive samples at each SYNC, before the cycle's record is made of its answer.
    let syncs = times(&drive, "/plant/sync");
    let first = syncs.iter().position(|&t| t > cycles[0] - period).unwrap();
    for (k, (&s, &c)) in syncs[first..].iter().zip(&cycles).enumerate() {
        assert!(
            s <= c && c - s < period / 2,
            "cycle {k}: the truth at {s} ns, the record at {c} ns"
        );
    }
    // Each frame at the instant its last bit is through, on both sides: every SYNC in the
    // daemon's log at the time the drive's has it, before the TPDOs it brought (the two
    // logs' clocks are each anchored to the epoch once: a constant offset of under 10 us).
    let syncs_on = |msgs: &[(String, u64, String)], topic: &str| -> Vec<i64> {
        msgs.iter()
            .filter(|(t, _, j)| t == topic && j.contains("\"text\":\"080#\""))
            .map(|&(_, ns, _)| ns as i64)
            .collect()
    };
    let (sent, heard) = (
        syncs_on(&daemon, "/daemon/can/tx"),
        syncs_on(&drive, "/emulator/can/rx"),
    );
    assert!(
        sent.len() > 2000 && sent.len() == heard.len(),
        "{} SYNCs",
        sent.len()
    );
    let offsets: Vec<i64> = sent.iter().zip(&heard).map(|(s, h)| s - h).collect();
    assert!(
        offsets[0].abs() < 10_000 && offsets.iter().all(|&o| o == offsets[0]),
        "the SYNCs' times differ between the two logs by {:?} .. {:?} ns",
        offsets.iter().min(),
        offsets.iter().max()
    );
    // SYNC, TPDO1 (8 bytes) and TPDO2 (4) at 1 Mbit/s: about 250 us.
    let s2f: Vec<f64> = daemon
        .iter()
        .filter(|(t, _, _)| t == "/loop/timing")
        .map(|(_, _, j)| {
            serde_json::from_str::<Value>(j).unwrap()["sync_to_feedback_us"]
                .as_f64()
                .unwrap()
        })
        .collect();
    assert!(
        s2f.iter().all(|&us| (200.0..320.0).contains(&us)),
        "SYNC to feedback {:?} .. {:?} us",
        s2f.iter().copied().reduce(f64::min),
        s2f.iter().copied().reduce(f64::max)
    );
    let stop = daemon
        .iter()
        .find(|(t, _, j)| t == "/log" && j.contains("stopping: Duration"))
        .map(|&(_, ns, _)| ns as i64)
        .unwrap();
    assert!(
        stop >= cycles[cycles.len() - 1] - LEAD_SLACK_NS,
        "the stop's log line at {} ns before the last cycle",
        cycles[cycles.len() - 1] - stop
    );
}

/// Experiment 1's config with a cycle period of `period_us` and `extra` TOML appended,
/// written into `dir`.
fn exp1_every(dir: &Path, period_us: u32, extra: &str) -> std::path::PathBuf {
    let text = std::fs::read_to_string(config("paper-exp1.toml")).unwrap();
    assert!(text.contains("period_us = 1000"));
    let cfg = dir.join(format!("exp1-{period_us}us.toml"));
    let text = text.replace("period_us = 1000", &format!("period_us = {period_us}"));
    std::fs::write(&cfg, format!("{text}\n{extra}")).unwrap();
    cfg
}

/// How far behind the run's timeline a log line stamped by the wall clock may fall: the
/// lead is set every 10 cycles, and the stop's line after the last.
const LEAD_SLACK_NS: i64 = 1_000_000;

/// A period the modeled bus cannot carry is not hidden: at 4 kHz a cycle's SYNC, TPDO1,
/// TPDO2 and RPDO take about 350 us of its 250 us at 1 Mbit/s, so every SYNC after the
/// first goes out late, counted and reported, and `analyze` classes the run overbooked;
/// at 1 kHz none does.
#[test]
fn a_lockstep_period_too_short_for_the_bus_is_counted() {
    let dir = Scratch::new("lockstep-late-syncs");
    let cfg = exp1_every(&dir, 250, "");
    let r = run(
        cfg.to_str().unwrap(),
        "lockstep",
        "0.2",
        &dir.join("4khz.mcap"),
    );
    assert_eq!(r["cycles"], 800, "{r}");
    assert_eq!(r["late_syncs"], 799, "{r}");
    // The MCAP says so too: analyze and export read it from /loop/timing.
    let mcap = dir.join("4khz.mcap");
    let a = hil_tests::json_of(&hil_tests::hil_daemon(&[
        "analyze".as_ref(),
        mcap.as_os_str(),
        "--json".as_ref(),
    ]));
    assert_eq!(a["late_syncs"], 799, "{a}");
    assert_eq!(a["class"], "overbooked", "{a}");
    let text = hil_tests::hil_daemon(&["analyze".as_ref(), mcap.as_os_str()]);
    let text = String::from_utf8_lossy(&text.stdout);
    assert!(text.contains("late SYNCs 799: "), "{text}");
    let csv = dir.join("csv");
    let out = hil_tests::hil_daemon(&[
        "export".as_ref(),
        mcap.as_os_str(),
        "--csv".as_ref(),
        csv.as_os_str(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let cycles = std::fs::read_to_string(csv.join("cycles.csv")).unwrap();
    let header: Vec<&str> = cycles.lines().next().unwrap().split(',').collect();
    let col = header.iter().position(|h| *h == "late_syncs").unwrap();
    let last = cycles.lines().last().unwrap().split(',').nth(col).unwrap();
    assert_eq!(last, "799");
    let r = run(
        &config("paper-exp1.toml"),
        "lockstep",
        "1",
        &dir.join("1khz.mcap"),
    );
    assert_eq!(r["cycles"], 1000, "{r}");
    assert_eq!(r["late_syncs"], 0, "{r}");
}

/// Two lockstep runs of one config are the same run, bus timing included. At 400 us a
/// cycle's frames leave the bus about 55 us idle, so a heartbeat there makes a SYNC late or
/// not, and two things made that chance: the tokio side's heartbeats, sent by the wall
/// clock (here every 10 ms of it, tens in a run), reached the modeled wire at whatever
/// cycle the wall clock had reached; and the drive's own heartbeats kept the phase the
/// wall clock gave them before the hand-over.
#[test]
fn two_lockstep_runs_of_one_config_are_the_same_record_for_record() {
    let dir = Scratch::new("lockstep-twice");
    let cfg = exp1_every(&dir, 400, "[limits]\nmaster_heartbeat_ms = 10\n");
    let topics = ["/control/cycle", "/loop/timing"];
    let mut runs = Vec::new();
    for i in 0..2 {
        let mcap = dir.join(format!("run-{i}.mcap"));
        let r = run(cfg.to_str().unwrap(), "lockstep", "5", &mcap);
        assert_eq!(r["cycles"], 12_500, "{r}");
        runs.push((r["late_syncs"].clone(), records(&mcap, &topics)));
    }
    assert_eq!(runs[0].0, runs[1].0, "late SYNCs");
    assert_eq!(runs[0].1.len(), 25_000);
    assert!(runs[0].1 == runs[1].1, "the same cycles and timing");
}

/// A drive that reboots mid-run (a supply dip) ends a lockstep run as it ends a threaded
/// one: its PDOs stopped with the reboot, so its state now is asked by SDO, in lockstep
/// through the cycle side, where the drive is, rather than taken from its last TPDO.
#[test]
fn a_drive_rebooted_in_lockstep_is_asked_its_state_as_in_asap() {
    let dir = Scratch::new("lockstep-reboot");
    let config = hil_tests::config_with(
        &dir,
        "paper-exp2.toml",
        "[emulator.faults]\npower_cycle_at_sync = 500",
    );
    for pace in ["lockstep", "asap"] {
        let mcap = dir.join(format!("{pace}.mcap"));
        let r = hil_tests::json_of(&hil_tests::daemon_run(
            &config,
            &mcap,
            &["--pace", pace, "--duration", "2"],
        ));
        assert_eq!(r["stop_cause"], "drive_rebooted", "{pace}: {r}");
        assert_eq!(r["exit_code"], 1, "{pace}: {r}");
        assert_eq!(r["final_state_from"], "sdo", "{pace}: {r}");
        assert_eq!(r["final_state"], "SwitchOnDisabled", "{pace}: {r}");
        assert_eq!(r["stop_confirmed"], true, "{pace}: {r}");
        // After the last SYNC (the bring-up read the statusword too), the statusword's
        // upload and the drive's answer (0x0240: switch on disabled), in the daemon's
        // log as the cycle's frames are, and in the drive's.
        let after_the_run = |log: &Path, side: &str| -> Vec<String> {
            let (rx, tx) = (format!("/{side}/can/rx"), format!("/{side}/can/tx"));
            let frames = records(log, &[&rx, &tx]);
            let last_sync = frames
                .iter()
                .rposition(|(_, j)| j.contains("\"text\":\"080#\""))
                .unwrap();
            frames[last_sync + 1..]
                .iter()
                .map(|(t, j)| format!("{t} {}", serde_json::from_str::<Value>(j).unwrap()["text"]))
                .collect()
        };
        let (request, answer) = ("\"601#4041600000000000\"", "\"581#4B41600040020000\"");
        let daemon = after_the_run(&mcap, "daemon");
        for f in [
            format!("/daemon/can/tx {request}"),
            format!("/daemon/can/rx {answer}"),
        ] {
            assert!(daemon.contains(&f), "{pace}: {f} in {daemon:?}");
        }
        let drive = after_the_run(&dir.join(format!("{pace}-emulator.mcap")), "emulator");
        for f in [
            format!("/emulator/can/rx {request}"),
            format!("/emulator/can/tx {answer}"),
        ] {
            assert!(drive.contains(&f), "{pace}: {f} in {drive:?}");
        }
    }
}

/// A lockstep run's daemon log holds the bring-up's traffic, as a threaded run's does:
/// the cycle's endpoint heard it before the hand-over, and the drive on the cycle thread
/// starts its queue with it. The same exchange, frame for frame, in both paces.
#[test]
fn a_lockstep_run_logs_the_bring_up_as_an_asap_run_does() {
    let dir = Scratch::new("lockstep-bring-up");
    let bring_up = |pace: &str| -> Vec<String> {
        let mcap = dir.join(format!("{pace}.mcap"));
        run(&config("paper-exp2.toml"), pace, "0.2", &mcap);
        records(&mcap, &["/daemon/can/rx", "/daemon/can/tx"])
            .into_iter()
            .map(|(_, j)| serde_json::from_str::<Value>(&j).unwrap())
            .filter(|f| ["SDO_RX", "SDO_TX", "NMT"].contains(&f["function"].as_str().unwrap_or("")))
            .map(|f| f["text"].as_str().unwrap().to_owned())
            .collect()
    };
    let (asap, lockstep) = (bring_up("asap"), bring_up("lockstep"));
    assert!(asap.len() > 100, "{asap:?}");
    assert_eq!(lockstep, asap);
}

/// A drive whose synchronous window (0x1007) was left at 200 us, shorter than the time
/// its command takes to come (the SYNC's and TPDOs' wire time, then the RPDO's: about
/// 330 us at 1 Mbit/s), would discard every command; the bring-up turns the window off,
/// and the run is the one without a window, record for record, its safe stop included
/// (whose commands come just before the next SYNC, after any window).
#[test]
fn a_drive_with_a_short_sync_window_runs_as_one_without() {
    let dir = Scratch::new("lockstep-sync-window");
    let windowed = hil_tests::config_with(
        &dir,
        "paper-exp2.toml",
        "[emulator.values]\n\"0x1007\" = 200",
    );
    let (a, b) = (dir.join("windowed.mcap"), dir.join("plain.mcap"));
    let r = run(windowed.to_str().unwrap(), "lockstep", "1", &a);
    run(&config("paper-exp2.toml"), "lockstep", "1", &b);
    let writes = r["drive"]["plan"]["writes"].as_array().unwrap();
    assert!(
        writes
            .iter()
            .any(|w| w["index"] == 0x1007 && w["value"] == "0x0"),
        "{writes:?}"
    );
    let cycles = |m: &Path| records(m, &["/control/cycle"]);
    assert_eq!(cycles(&a).len(), 1000);
    assert_eq!(cycles(&a), cycles(&b));
    let (a, b) = (
        dir.join("windowed-emulator.mcap"),
        dir.join("plain-emulator.mcap"),
    );
    assert_eq!(records(&a, &["/plant/sync"]), records(&b, &["/plant/sync"]));
    let events = records(&a, &["/drive/event"]);
    assert!(
        !events.iter().any(|(_, j)| j.contains("RpdoOutsideWindow")),
        "{events:?}"
    );
}

/// A run the host holds still (here SIGSTOP for 600 ms of wall time, as a debugger, a
/// loaded machine or a hypervisor's steal can), then ends with SIGTERM: its report, and
/// what the daemon logged. `ready` is the log line after which the cycle runs.
fn held_still_by_the_host(pace: &str, ready: &str) -> (Value, String) {
    use std::io::BufRead;
    use std::time::Duration;
    let dir = Scratch::new(&format!("{pace}-stall"));
    // The miss limit widened: a realtime run at 1 kHz on a loaded test machine (a debug
    // build, other tests beside it) once missed its feedback 8 times in its first 36
    // periods and stopped with no_feedback before it was held still.
    let config = hil_tests::config_with(
        &dir,
        "paper-exp2.toml",
        "[logging]\ncycle_records = false\n[limits]\nmax_missed_feedback = 100",
    );
    let mut child = Command::new(bin_path("hil-daemon"))
        .args(["run", "--config", config.to_str().unwrap(), "--pace", pace])
        .args(["--duration", "inf", "--json", "--mcap"])
        .arg(dir.join("s.mcap"))
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let pid = child.id() as libc::pid_t;
    let mut stderr = std::io::BufReader::new(child.stderr.take().unwrap()).lines();
    assert!(
        stderr
            .by_ref()
            .map_while(Result::ok)
            .any(|l| l.contains(ready)),
        "no {ready:?}"
    );
    let drain = std::thread::spawn(move || stderr.map_while(Result::ok).collect::<Vec<_>>());
    let signal = |s: libc::c_int| {
        // SAFETY: a signal to the child this test started and has not waited for yet.
        assert_eq!(unsafe { libc::kill(pid, s) }, 0);
    };
    // Running: the supervisor has the drive's heartbeats (one every 100 ms). Then held
    // still, and let go again; the supervisor polls every 5 ms, so 300 ms is long enough
    // for it and the drive to act on a loss.
    std::thread::sleep(Duration::from_millis(300));
    signal(libc::SIGSTOP);
    std::thread::sleep(Duration::from_millis(600));
    signal(libc::SIGCONT);
    std::thread::sleep(Duration::from_millis(300));
    signal(libc::SIGTERM);
    let out = child.wait_with_output().unwrap();
    let said = drain.join().unwrap().join("\n");
    let r: Value = serde_json::from_slice(&out.stdout).unwrap();
    (r, said)
}

/// In lockstep the drive is on the cycle thread and beats in the run's virtual time, so no
/// wall-clock watch takes its heartbeat for lost (3 periods, 300 ms).
#[test]
fn a_lockstep_run_held_still_by_the_host_goes_on_where_it_was() {
    let (r, said) = held_still_by_the_host("lockstep", "the drive runs on the cycle thread");
    assert_eq!(r["stop_cause"], "sigterm", "{r}\n{said}");
}

/// In asap the embedded drive has a thread of its own and both sides watch by the wall
/// clock: the daemon the drive's heartbeat (300 ms), the drive the daemon's heartbeat and
/// its SYNCs (500 periods). Each sees that it was held still (its poll or its wake-up far
/// later than it had leave to) and starts its watches again; the drive, its plant on the
/// sync clock, hears what came during the stall at its end. Before, this run ended within
/// a millisecond of SIGCONT with the drive's EMCY 0x8130 or 0x8700, or heartbeat_lost.
#[test]
fn an_asap_run_held_still_by_the_host_goes_on_where_it_was() {
    let (r, said) = held_still_by_the_host("asap", "the drive is under control");
    assert_eq!(r["stop_cause"], "sigterm", "{r}\n{said}");
    assert!(
        said.contains("the host held this process still for"),
        "{said}"
    );
}

/// In realtime the same stall is the master's, and the drive reacts as a real one does:
/// its fault reaction (EMCY 0x8130 or 0x8700), and the run's safe stop, confirmed. The stop
/// cause is whichever of the drive's two signs of it the daemon meets first once it runs
/// again: the EMCY (the supervisor, `emcy`) or the fault in the statusword of its next
/// TPDO (the cycle, `drive_fault`); both come within a millisecond of SIGCONT.
#[test]
fn a_realtime_run_held_still_by_the_host_ends_in_the_drives_fault_reaction() {
    let (r, said) = held_still_by_the_host("realtime", "the drive is under control");
    assert!(
        r["stop_cause"] == "drive_fault" || r["stop_cause"] == "emcy",
        "{r}\n{said}"
    );
    assert_eq!(r["final_state"], "Fault", "{r}\n{said}");
    assert_eq!(r["stop_confirmed"], true, "{r}\n{said}");
    assert!(
        said.contains("EMCY from node 1: 0x8130") || said.contains("EMCY from node 1: 0x8700"),
        "{said}"
    );
}

/// A safe stop the drive never confirms (its every TPDO one byte short) lasts the stop
/// timeout of the run's own time in lockstep, as every other wait there does: 1000
/// periods of SYNC and 2 rejected TPDOs each, after the 5 cycles without feedback that
/// stopped the run (a real drive's miss limit, set here: the embedded drive's default is
/// its SYNC-loss window); the same in two runs, however fast the host runs them.
#[test]
fn an_unconfirmed_safe_stop_in_lockstep_lasts_its_timeout_in_virtual_time() {
    let dir = Scratch::new("lockstep-unconfirmed-stop");
    let config = hil_tests::config_with(
        &dir,
        "paper-exp2.toml",
        "[limits]\nmax_missed_feedback = 5\n[emulator.faults]\ncorrupt_tpdo_fraction = 1.0",
    );
    // The frames from the first SYNC on, each at its time after it (the bring-up before
    // it is on the wall clock), in time order: the final SDO's request and answer are
    // logged by two threads, in either order.
    let frames = |mcap: &Path| -> Vec<(u64, String, String)> {
        let back = read_messages(&std::fs::read(mcap).unwrap()).unwrap();
        let frames: Vec<_> = back
            .messages
            .into_iter()
            .filter(|(t, _, _)| t.starts_with("/daemon/can/"))
            .collect();
        let first = frames
            .iter()
            .position(|(_, _, j)| j.contains("\"text\":\"080#\""))
            .unwrap();
        let t0 = frames[first].1;
        let mut after: Vec<_> = frames[first..]
            .iter()
            .map(|(t, at, j)| (at - t0, t.clone(), j.clone()))
            .collect();
        after.sort();
        after
    };
    let runs: Vec<_> = (0..2)
        .map(|i| {
            let mcap = dir.join(format!("run-{i}.mcap"));
            let r = hil_tests::json_of(&hil_tests::daemon_run(
                &config,
                &mcap,
                &["--pace", "lockstep", "--duration", "1"],
            ));
            (r, frames(&mcap))
        })
        .collect();
    for (r, _) in &runs {
        hil_tests::assert_stop(r, "no_feedback");
        assert_eq!(r["rejected_frames"], 2 * (5 + 1000), "{r}");
    }
    assert!(runs[0].1 == runs[1].1, "the same frames at the same times");
}

/// How far a run's figures are the gains' and not the integrator's (README, under the
/// paper's experiments): the robust gains' 10 s run with the Taylor series (the default)
/// and with Dormand-Prince at the same tolerance. Slow sliding on the falling branch of
/// the Stribeck curve amplifies their 1e-12 rad differences until a stick decides on them,
/// so the final errors differ (0.270 against 0.288 mrad); the class, the settling time to
/// the millisecond's tens and the final error to 0.05 mrad do not.
#[test]
fn the_robust_gains_figures_are_the_gains_whatever_the_exact_integrator() {
    let dir = Scratch::new("integrators");
    let analysed = |method: &str| {
        let cfg = hil_tests::config_with(
            &dir,
            "robust-1khz.toml",
            &format!("[emulator.integrator]\nmethod = \"{method}\""),
        );
        let mcap = dir.join(format!("{method}.mcap"));
        run(cfg.to_str().unwrap(), "lockstep", "10", &mcap);
        hil_tests::analyze(&mcap, None)
    };
    let (taylor, dp) = (analysed("taylor"), analysed("adaptive"));
    let f = |a: &Value, k: &str| a[k].as_f64().unwrap();
    assert_eq!(taylor["class"], "settled");
    assert_eq!(taylor["class"], dp["class"]);
    assert!(
        (f(&taylor, "settling_time_s") - f(&dp, "settling_time_s")).abs() < 0.02,
        "{taylor}\n{dp}"
    );
    let (a, b) = (f(&taylor, "final_error_rad"), f(&dp, "final_error_rad"));
    assert!((a - b).abs() < 5e-5, "final errors {a} and {b}");
    // They do differ, as the README says: should the two come to agree, its paragraph on
    // how far the last digits hold is to change.
    assert!((a - b).abs() > 1e-7, "final errors {a} and {b}");
}
