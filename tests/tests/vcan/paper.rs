//! The paper's experiments on vcan0, daemon and emulator as separate processes: in `asap`
//! pace (the loop must be exactly the in-process loop), in `realtime` pace at 1 kHz (how the
//! host holds the deadlines is recorded), the discrete delay-aware design beside the
//! paper's controller, and `wall` clock runs.

use std::path::{Path, PathBuf};
use std::process::Command;

use hil_log::read_messages;
use hil_tests::{Daemon, Scratch, analyze, bin_path, stop_emulator};
use serde_json::Value;

const EXP1: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/paper-exp1.toml");
const EXP2: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/paper-exp2.toml");
const DISCRETE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/discrete-1khz.toml");

/// A finished run: the daemon's summary and both MCAPs.
struct Run {
    json: Value,
    daemon: PathBuf,
    emulator: PathBuf,
}

impl Run {
    fn analysis(&self) -> Value {
        analyze(&self.daemon, Some(&self.emulator))
    }
}

/// `plant-emulator` and `hil-daemon run` on the suite's interface; the emulator is ended
/// with SIGTERM after the daemon's run, so both MCAPs are complete.
fn on_vcan(config: &str, dir: &Path, daemon_args: &[&str], emulator_args: &[&str]) -> Run {
    let emulator = dir.join("emulator.mcap");
    let daemon = dir.join("daemon.mcap");
    let emu = hil_tests::emulator(config, &emulator, emulator_args);
    let (status, json) = Daemon::spawn(config, &daemon, daemon_args).finish();
    stop_emulator(emu);
    assert!(status.success(), "{json}");
    Run {
        json,
        daemon,
        emulator,
    }
}

/// The same config with the embedded emulator (in-process bus), `asap`.
fn in_process(config: &str, dir: &Path, duration: &str) -> Run {
    let daemon = dir.join("inproc.mcap");
    let out = Command::new(bin_path("hil-daemon"))
        .args(["run", "--config", config, "--pace", "asap", "--json"])
        .args(["--duration", duration, "--mcap"])
        .arg(&daemon)
        .output()
        .expect("run hil-daemon");
    let json: Value = serde_json::from_slice(&out.stdout).expect("JSON summary");
    assert!(out.status.success(), "{json}");
    Run {
        json,
        emulator: dir.join("inproc-emulator.mcap"),
        daemon,
    }
}

/// The `/control/cycle` records of a daemon MCAP, as logged.
fn cycles(mcap: &Path) -> Vec<String> {
    let back = read_messages(&std::fs::read(mcap).expect("MCAP")).expect("readable");
    assert!(!back.truncated, "{} is complete", mcap.display());
    back.messages
        .into_iter()
        .filter(|(t, _, _)| t == "/control/cycle")
        .map(|(_, _, j)| j)
        .collect()
}

fn fraction(a: &Value, partition: &str) -> f64 {
    a["partitions"][partition]["fraction"]
        .as_f64()
        .expect("partition fraction")
}

fn assert_clean_stop(v: &Value) {
    hil_tests::assert_stop(v, "duration");
    assert_eq!(v["stop_confirmed"], true, "{v}");
    assert_eq!(v["final_state"], "SwitchOnDisabled", "{v}");
}

fn summary(name: &str, a: &Value) -> String {
    let lc = &a["limit_cycle"];
    format!(
        "{name:<22} rise {:>7} s  overshoot {:>6.2} %  settling {:>7} s  final {:+.5} rad  \
         limit cycle {}  BM-high {:.1} %  CM-low {:.1} %",
        a["rise_time_s"],
        a["overshoot_percent"].as_f64().unwrap_or(f64::NAN),
        a["settling_time_s"],
        a["final_error_rad"].as_f64().unwrap_or(f64::NAN),
        if lc.is_null() {
            "none".to_owned()
        } else {
            format!(
                "{} {:.4} rad / {:.4} s",
                lc["kind"], lc["amplitude_rad"], lc["period_s"]
            )
        },
        100.0 * fraction(a, "BM-high"),
        100.0 * fraction(a, "CM-low"),
    )
}

/// Paper, section 4, and what the sampled, delayed loop really does (README, Results).
fn assert_verdict(config: &str, a: &Value) {
    let period = a["limit_cycle"]["period_s"].as_f64();
    if config == EXP1 {
        // Experiment 1 (BM-high design) hunts: over 10 s it rises without much overshoot,
        // sticks short of the reference outside the 2 % band in contact mode, and has not
        // yet slipped again (the stick-slip period is 16.75 s; the 60 s in-process test
        // `experiment_1_hunts_in_a_stick_slip_limit_cycle` shows two periods).
        assert!(a["settling_time_s"].is_null(), "never settles: {a}");
        let e = a["final_error_rad"].as_f64().expect("final error");
        assert!((0.01..0.03).contains(&e), "stuck short of the step: {a}");
        assert!(fraction(a, "CM-low") > 0.9, "{a}");
    } else if config == EXP2 {
        // Experiment 2 (CM-low design): the paper shows a clean response; sampled at 1 kHz
        // with the PDO delay the motor chatters across the backlash gap every 4 ms.
        let p = period.expect("a limit cycle");
        assert!((0.0035..0.0045).contains(&p), "{a}");
        assert!(
            a["limit_cycle"]["amplitude_rad"].as_f64() < Some(0.002),
            "{a}"
        );
        assert!(fraction(a, "BM-high") > 0.9, "{a}");
        assert!(
            a["final_error_rad"].as_f64().map(f64::abs) < Some(0.02),
            "{a}"
        );
    } else {
        // The discrete delay-aware design on the same plant: chatters too, every 10 ms.
        let p = period.expect("a limit cycle");
        assert!((0.009..0.011).contains(&p), "{a}");
        assert!(fraction(a, "BM-high") + fraction(a, "BM-low") > 0.95, "{a}");
    }
}

#[test]
#[ignore = "needs a vcan interface: run tests/run.sh"]
fn paper_experiments_in_asap_pace_are_the_in_process_loop_exactly() {
    let mut table = Vec::new();
    for (name, config) in [
        ("experiment 1", EXP1),
        ("experiment 2", EXP2),
        ("discrete (CM-low)", DISCRETE),
    ] {
        let dir = Scratch::new("paper-asap");
        let slack = vm_slack(config, &dir);
        let run = on_vcan(&slack, &dir, &["--pace", "asap", "--duration", "10"], &[]);
        assert_clean_stop(&run.json);
        assert_eq!(run.json["cycles"], 10_000, "{}", run.json);
        assert_eq!(run.json["missed_feedback"], 0, "{}", run.json);
        // Sync clock, asap: vcan0 and two processes change nothing in the loop.
        let reference = in_process(&slack, &dir, "10");
        let (ours, theirs) = (cycles(&run.daemon), cycles(&reference.daemon));
        assert_eq!(ours.len(), 10_000);
        if let Some(k) = (0..ours.len()).find(|&k| ours[k] != theirs[k]) {
            panic!(
                "{name}: cycle {k} differs\n vcan0:      {}\n in-process: {}",
                ours[k], theirs[k]
            );
        }
        let back = read_messages(&std::fs::read(&run.emulator).expect("MCAP")).expect("readable");
        let syncs = back.messages.iter().filter(|(t, _, _)| t == "/plant/sync");
        assert!(syncs.count() >= 10_000, "the emulator saw every SYNC");
        let a = run.analysis();
        assert_eq!(a["truncated"], false);
        assert_verdict(config, &a);
        table.push(summary(name, &a));
    }
    eprintln!(
        "asap, sync clock, 1 kHz, 10 s on vcan0:\n{}",
        table.join("\n")
    );
}

/// The config with limits and watchdogs that record instead of stopping: these runs
/// measure how the host holds 1 kHz (a loaded host, e.g. the TCG VM, stalls both
/// processes for longer than the 300 ms heartbeat timeouts); stopping on the miss limit,
/// a lost heartbeat or SYNC is the fault tests' business.
fn recording_config(config: &str, dir: &Path) -> String {
    let text = std::fs::read_to_string(config).expect("config");
    let text = wide_sync_loss(config, &text)
        + "\n[limits]\nmax_missed_feedback = 4000000000\nmax_position_rad = 1e9\n\
           max_velocity_rad_per_s = 1e9\n"
        + HEARTBEATS_2_S;
    let path = dir.join("recording.toml");
    std::fs::write(&path, text).expect("write config");
    path.to_str().expect("utf-8").to_owned()
}

/// `text`, the config at `config`, with its SYNC-loss window widened from the 500 periods
/// the paper's configs already give it to 60 000 (a minute at 1 kHz).
fn wide_sync_loss(config: &str, text: &str) -> String {
    assert!(text.contains("sync_loss_periods = 500"), "{config}");
    text.replace("sync_loss_periods = 500", "sync_loss_periods = 60000")
}

/// Both heartbeats every 2 s (each side times out after 6 s), for the VM: there a vCPU
/// can stall for hundreds of ms while the other runs on, and a heartbeat timer due on
/// the stalled one fires that late. With the defaults' 100 ms (300 ms timeouts) a CI run
/// saw the drive fault with 0x8130 in an asap run whose cycles never waited 25 ms.
const HEARTBEATS_2_S: &str = "drive_heartbeat_ms = 2000\nmaster_heartbeat_ms = 2000\n";

/// `config` with the VM's slack: [`HEARTBEATS_2_S`], a feedback window of 2 s where asap's
/// default is 100 periods, and a SYNC-loss window of 60 s. A vCPU stall of hundreds of ms
/// would otherwise cost a cycle its feedback (a CI run of the asap test below saw one miss
/// in 10 000 cycles whose answered feedback never took 20 ms) and the exact identity with
/// the in-process run with it. The loop's records are those of `config`: none of the
/// windows is in them while nothing is missed.
fn vm_slack(config: &str, dir: &Path) -> String {
    let text = std::fs::read_to_string(config).expect("config");
    assert!(!text.contains("[limits]"), "{config} has its own [limits]");
    assert_eq!(
        text.matches("[cycle]\n").count(),
        1,
        "{config}: one [cycle] table"
    );
    assert!(
        !text.contains("feedback_timeout_us"),
        "{config} sets its own feedback window"
    );
    let text = wide_sync_loss(config, &text)
        .replace("[cycle]\n", "[cycle]\nfeedback_timeout_us = 2000000\n");
    let path = dir.join("vm-slack.toml");
    std::fs::write(&path, text + "\n[limits]\n" + HEARTBEATS_2_S).expect("write config");
    path.to_str().expect("utf-8").to_owned()
}

fn timing_line(v: &Value) -> String {
    let t = &v["timing_us"];
    format!(
        "cycles {} missed {} overruns {}; wake p50 {:.0} p99 {:.0} max {:.0} us; \
         SYNC->feedback p50 {:.0} p99 {:.0} us",
        v["cycles"],
        v["missed_feedback"],
        v["overruns"],
        t["wake_latency"]["p50"].as_f64().unwrap_or(f64::NAN),
        t["wake_latency"]["p99"].as_f64().unwrap_or(f64::NAN),
        t["wake_latency"]["max"].as_f64().unwrap_or(f64::NAN),
        t["sync_to_feedback"]["p50"].as_f64().unwrap_or(f64::NAN),
        t["sync_to_feedback"]["p99"].as_f64().unwrap_or(f64::NAN),
    )
}

#[test]
#[ignore = "needs a vcan interface: run tests/run.sh"]
fn paper_experiments_in_realtime_pace_at_1_khz() {
    for (name, config) in [("experiment 1", EXP1), ("experiment 2", EXP2)] {
        let dir = Scratch::new("paper-realtime");
        let recording = recording_config(config, &dir);
        let run = on_vcan(
            &recording,
            &dir,
            &["--pace", "realtime", "--duration", "10"],
            &[],
        );
        assert_clean_stop(&run.json);
        let a = run.analysis();
        assert_eq!(a["truncated"], false);
        let total: f64 = ["BM-low", "BM-high", "CM-low", "CM-high"]
            .iter()
            .map(|p| fraction(&a, p))
            .sum();
        assert!((total - 1.0).abs() < 1e-9, "{a}");
        eprintln!(
            "{name}, realtime 1 kHz on vcan0: {}",
            timing_line(&run.json)
        );
        eprintln!("{}", summary(name, &a));
        let held = run.json["missed_feedback"] == 0 && run.json["overruns"] == 0;
        if held {
            // Every deadline held: in sync clock that is the asap loop, record for record.
            assert_eq!(
                cycles(&run.daemon),
                cycles(&in_process(config, &dir, "10").daemon)
            );
            assert_verdict(config, &a);
        } else {
            // A host that cannot hold 1 kHz (the TCG VM cannot: README, Tests): each late
            // feedback holds the last command one more period, a longer delay than the
            // design assumed. Recorded, and the stop is still orderly.
            eprintln!("{name}: the host did not hold 1 kHz; verdict not compared");
        }
    }
}

#[test]
#[ignore = "needs a vcan interface: run tests/run.sh"]
fn wall_clock_runs_record_their_timing() {
    let dir = Scratch::new("paper-wall");
    let recording = recording_config(EXP2, &dir);
    let run = on_vcan(
        &recording,
        &dir,
        &["--pace", "realtime", "--duration", "5"],
        &["--clock", "wall"],
    );
    assert_clean_stop(&run.json);
    let t = &run.json["timing_us"];
    assert!(
        t["wake_latency"]["count"].as_u64() > Some(0),
        "{}",
        run.json
    );
    // The plant followed the wall clock: its time at each SYNC grows with the SYNCs' own
    // arrival times, not with the number of SYNCs.
    let back = read_messages(&std::fs::read(&run.emulator).expect("MCAP")).expect("readable");
    let samples: Vec<(u64, f64)> = back
        .messages
        .iter()
        .filter(|(t, _, _)| t == "/plant/sync")
        .map(|(_, at, j)| {
            let v: Value = serde_json::from_str(j).expect("JSON");
            (*at, v["truth"]["t_s"].as_f64().expect("plant time"))
        })
        .collect();
    assert!(samples.len() > 100, "{} SYNC samples", samples.len());
    if let Some(k) = (1..samples.len()).find(|&k| samples[k].1 <= samples[k - 1].1) {
        panic!(
            "plant time grows: SYNC samples {} and {k} (logged at {} and {} ns) both at \
             {} s and {} s",
            k - 1,
            samples[k - 1].0,
            samples[k].0,
            samples[k - 1].1,
            samples[k].1
        );
    }
    let (first, last) = (samples[0], samples[samples.len() - 1]);
    let plant_s = last.1 - first.1;
    let wall_s = (last.0 - first.0) as f64 / 1e9;
    eprintln!(
        "wall clock, realtime 1 kHz on vcan0: {}; plant {plant_s:.3} s over {wall_s:.3} s of \
         logged wall time across {} SYNCs",
        timing_line(&run.json),
        samples.len()
    );
    eprintln!("{}", summary("experiment 2, wall", &run.analysis()));
}
