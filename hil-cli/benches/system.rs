//! The loop against the machine's and the bus's limits: whole `hil-daemon run`s with the
//! embedded emulator, measured and printed as a table (BENCHMARKS.md), and beside the
//! emulation speed the MCAP writers' floor (`system/floor.rs`). Nothing here asserts on a
//! time.
//!
//!   cargo bench -p hil-cli --bench system
//!
//! Environment: `HIL_BENCH_SECONDS` (length of each realtime run, default 60),
//! `HIL_BENCH_REPEATS` (latency repeats, default 2), `HIL_BENCH_ONLY` (comma-separated
//! subset of latency,fifo,traces,profile,rate,sweep,speed,cost,readers). `fifo`, `traces` and
//! `profile` need SCHED_FIFO (root or CAP_SYS_NICE) and cyclictest (Debian's rt-tests),
//! `profile` also perf (Debian's linux-perf) and the kernel's tracepoints (root);
//! `HIL_BENCH_FIFO_SECONDS` (each of fifo's alternating runs, default 20; the length of
//! the traces and profile runs, default 60). `traces` writes `target/bench/rt-traces.{csv,png}`;
//! `HIL_BENCH_TRACES_CPU` puts its daemon on that CPU (default the last).

#[path = "system/floor.rs"]
mod floor;
#[path = "system/profile.rs"]
mod profile;

use std::path::{Path, PathBuf};
use std::process::Command;

use can_protocol::bus::wire::{Stuffing, frame_bits};
use can_protocol::text::parse_frame;
use hil_daemon::config::Config;
use hil_daemon::controller::{Controller, Measurement, reference};
use hil_daemon::run::gains_of;
use hil_log::read_messages;
use plant_model::physics::{IntegratorConfig, Method, Plant};
use serde_json::Value;
use std::hint::black_box;
use std::time::Instant;

const DAEMON: &str = env!("CARGO_BIN_EXE_hil-daemon");
const CONFIGS: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs");

/// The sections `HIL_BENCH_ONLY` may name.
const SECTIONS: [&str; 9] = [
    "latency", "fifo", "traces", "profile", "rate", "sweep", "speed", "cost", "readers",
];

/// `$name` as a positive integer, `default` when unset; anything else stops the bench
/// with the variable and the value named, rather than running with a figure nobody set.
fn env_u64(name: &str, default: u64) -> u64 {
    match std::env::var(name) {
        Err(_) => default,
        Ok(v) => match v.parse::<u64>() {
            Ok(n) if n > 0 => n,
            _ => panic!("{name}={v:?}: expected a positive integer"),
        },
    }
}

/// A scratch directory for the runs' configs and MCAPs.
fn scratch() -> PathBuf {
    let d = std::env::temp_dir().join(format!("hil-bench-{}", std::process::id()));
    std::fs::create_dir_all(&d).expect("scratch dir");
    d
}

/// Limits that record instead of stopping, for the realtime runs: a shared machine stalls
/// for milliseconds now and then, and 5 missed feedbacks in a row would end the run early
/// (the misses are reported either way).
const RECORD: &str = "[limits]\nmax_missed_feedback = 4000000000\n";

/// `configs/NAME.toml` with `extra` TOML appended, written to `dir`.
fn config(dir: &Path, name: &str, tag: &str, extra: &str) -> PathBuf {
    let text = std::fs::read_to_string(format!("{CONFIGS}/{name}.toml")).expect("config");
    let path = dir.join(format!("{name}-{tag}.toml"));
    std::fs::write(&path, format!("{text}\n{extra}\n")).expect("write config");
    path
}

/// One `hil-daemon run --json`: its summary.
fn run(config: &Path, mcap: &Path, pace: &str, duration_s: f64) -> Value {
    run_command(Command::new(DAEMON), config, mcap, pace, duration_s)
}

/// [`run`] as the arguments of `cmd` (the daemon, or a wrapper's command line ending in it).
fn run_command(mut cmd: Command, config: &Path, mcap: &Path, pace: &str, duration_s: f64) -> Value {
    let out = cmd
        .args(["run", "--json", "--overwrite", "--pace", pace, "--duration"])
        .arg(duration_s.to_string())
        .arg("--config")
        .arg(config)
        .arg("--mcap")
        .arg(mcap)
        .output()
        .expect("start hil-daemon");
    let v: Value = serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "no JSON from hil-daemon ({e}): {}",
            String::from_utf8_lossy(&out.stderr)
        )
    });
    if v["stop_cause"] != "duration" {
        eprintln!("note: run ended early: {}", v["stop_cause"]);
    }
    v
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or(f64::NAN)
}

/// p50, p99, max of a latency histogram of 1 us buckets.
fn percentiles(hist: &[u64], max: f64) -> (f64, f64, f64) {
    let total: u64 = hist.iter().sum();
    let at = |q: f64| {
        let want = (q * total as f64).ceil() as u64;
        let mut acc = 0;
        for (us, n) in hist.iter().enumerate() {
            acc += n;
            if acc >= want {
                return us as f64;
            }
        }
        max
    };
    (at(0.50), at(0.99), max)
}

/// `cyclictest` at the daemon's period, priority and policy (SCHED_OTHER, no priority,
/// no mlockall, no /dev/cpu_dma_latency: `--default-system`), one thread, absolute
/// clock_nanosleep. It keeps the default 50 us timer slack; the daemon sets 1 ns.
fn cyclictest(period_us: u64, seconds: u64) -> Option<(f64, f64, f64)> {
    cyclictest_with(
        &[
            "-q",
            "--default-system",
            "--policy=other",
            "-t1",
            "-h",
            "20000",
        ],
        period_us,
        seconds,
    )
}

/// `cyclictest` with `args`, one thread at `period_us` for `seconds`: p50, p99, max \[us\].
fn cyclictest_with(args: &[&str], period_us: u64, seconds: u64) -> Option<(f64, f64, f64)> {
    let out = Command::new("cyclictest")
        .args(args)
        .arg(format!("-i{period_us}"))
        .arg(format!("-D{seconds}"))
        .output()
        .map_err(|e| eprintln!("note: cyclictest not run ({e}); install rt-tests"))
        .ok()?;
    let text = String::from_utf8_lossy(&out.stdout);
    let mut hist = vec![0u64; 20_001];
    let mut max = f64::NAN;
    for line in text.lines() {
        if let Some(rest) = line.strip_prefix("# Max Latencies:") {
            max = rest.trim().parse().unwrap_or(f64::NAN);
        } else if !line.starts_with('#') {
            let mut it = line.split_whitespace();
            if let (Some(a), Some(b)) = (it.next(), it.next())
                && let (Ok(us), Ok(n)) = (a.parse::<usize>(), b.parse::<u64>())
                && us < hist.len()
            {
                hist[us] = n;
            }
        }
    }
    Some(percentiles(&hist, max))
}

fn latency(dir: &Path, seconds: u64, repeats: u64) {
    println!("\n## 1. Wake-up latency, realtime 1 kHz, {seconds} s each, in-process, sync clock");
    println!(
        "| run | daemon p50 | p99 | max | steal, all CPUs | cyclictest p50 | p99 | max | steal, all CPUs | p99 ratio |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|");
    let cfg = config(dir, "paper-exp2", "latency", RECORD);
    for k in 1..=repeats {
        let steal = profile::Steal::now();
        let v = run(&cfg, &dir.join("latency.mcap"), "realtime", seconds as f64);
        let d_steal = steal.since_ms_all();
        let w = &v["timing_us"]["wake_latency"];
        let (d50, d99, dmax) = (f(&w["p50"]), f(&w["p99"]), f(&w["max"]));
        let steal = profile::Steal::now();
        let (c50, c99, cmax) = cyclictest(1000, seconds).unwrap_or((f64::NAN, f64::NAN, f64::NAN));
        let c_steal = steal.since_ms_all();
        println!(
            "| {k} | {d50:.0} us | {d99:.0} us | {dmax:.0} us | {d_steal:.0} ms | {c50:.0} us | {c99:.0} us | \
             {cmax:.0} us | {c_steal:.0} ms | {:.2} |",
            d99 / c99
        );
        println!(
            "|   | missed {} overruns {} |",
            v["missed_feedback"], v["overruns"]
        );
    }
}

/// The thread plan of a bench PC (ARCHITECTURE.md): the cycle thread SCHED_FIFO 80 with
/// its memory locked, on the last CPU with the embedded drive's thread (79), the rest
/// kept off it, the CPU wake-up latency held at 0 (as cyclictest holds it); `period_us` the
/// cycle period.
fn fifo_config(dir: &Path, tag: &str, period_us: u64) -> PathBuf {
    let last = std::thread::available_parallelism().map_or(1, |n| n.get()) - 1;
    fifo_config_on(dir, tag, period_us, last)
}

/// [`fifo_config`] with the cycle and drive threads on CPU `cpu`.
fn fifo_config_on(dir: &Path, tag: &str, period_us: u64, last: usize) -> PathBuf {
    let text = std::fs::read_to_string(format!("{CONFIGS}/paper-exp2.toml")).expect("config");
    let text = text.replace(
        "[cycle]\n",
        &format!(
            "[cycle]\npriority = 80\nlock_memory = true\ncpu = {last}\ndrive_cpu = {last}\ncpu_dma_latency_us = 0\n"
        ),
    );
    let text = text.replace("period_us = 1000", &format!("period_us = {period_us}"));
    let path = dir.join(format!("paper-exp2-{tag}.toml"));
    std::fs::write(&path, format!("{text}\n{RECORD}\n")).expect("write config");
    path
}

/// Under SCHED_FIFO: the daemon (thread plan above) and `cyclictest -m -p80 --policy=fifo`
/// on the same CPU, alternating three times for `seconds` each; then the highest cycle
/// rate that runs 60 s with no missed feedback and no overrun.
fn fifo(dir: &Path, seconds: u64) {
    let last = std::thread::available_parallelism().map_or(1, |n| n.get()) - 1;
    println!(
        "\n## 1b. Wake-up latency under SCHED_FIFO 80, 1 kHz, {seconds} s each, alternating (CPU {last})"
    );
    println!(
        "| run | daemon p50 | p99 | max | missed | overruns | steal | cyclictest p50 | p99 | max | steal | p99 ratio |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|");
    let cfg = fifo_config(dir, "fifo", 1000);
    let affinity = format!("-a{last}");
    for k in 1..=3 {
        let steal = profile::Steal::now();
        let v = run(&cfg, &dir.join("fifo.mcap"), "realtime", seconds as f64);
        let d_steal = steal.since_ms(last);
        let steal = profile::Steal::now();
        let w = &v["timing_us"]["wake_latency"];
        let (d50, d99, dmax) = (f(&w["p50"]), f(&w["p99"]), f(&w["max"]));
        let (c50, c99, cmax) = cyclictest_with(
            &[
                "-q",
                "-m",
                "-p80",
                "--policy=fifo",
                "-t1",
                &affinity,
                "-h",
                "20000",
            ],
            1000,
            seconds,
        )
        .unwrap_or((f64::NAN, f64::NAN, f64::NAN));
        let c_steal = steal.since_ms(last);
        println!(
            "| {k} | {d50:.0} us | {d99:.0} us | {dmax:.0} us | {} | {} | {d_steal:.0} ms | {c50:.0} us | {c99:.0} us | {cmax:.0} us | {c_steal:.0} ms | {:.2} |",
            v["missed_feedback"],
            v["overruns"],
            d99 / c99
        );
    }
    println!(
        "\n| rate (60 s, SCHED_FIFO) | missed feedback | overruns | wake p99 | max | steal on its CPU |"
    );
    println!("|---|---|---|---|---|---|");
    for period_us in [1000, 500, 400] {
        let cfg = fifo_config(dir, &format!("rate{period_us}"), period_us);
        let steal = profile::Steal::now();
        let v = run(&cfg, &dir.join("fifo-rate.mcap"), "realtime", 60.0);
        let w = &v["timing_us"]["wake_latency"];
        println!(
            "| {:.1} kHz | {} | {} | {:.0} us | {:.0} us | {:.0} ms |",
            1000.0 / period_us as f64,
            v["missed_feedback"],
            v["overruns"],
            f(&w["p99"]),
            f(&w["max"]),
            steal.since_ms(last)
        );
    }
}

/// Now as Unix-epoch nanoseconds, the MCAP log time's clock.
fn unix_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

/// The daemon and cyclictest at once, each on a core of its own at SCHED_FIFO 80: the
/// daemon with the thread plan on CPU `daemon_cpu`, `cyclictest -v` on CPU 0 (the last
/// when the daemon has 0). Both wake-up series go to `target/bench/rt-traces.csv` and
/// `.png`, and the table counts the late wake-ups of each: a stall that cyclictest sees
/// too is the machine's, not the daemon's. cyclictest prints sample numbers, not times:
/// its series is drawn against sample number x period, which drifts from wall time by the
/// samples it loses.
fn traces(dir: &Path, seconds: u64, daemon_cpu: usize) {
    let last = std::thread::available_parallelism().map_or(1, |n| n.get()) - 1;
    let ct_cpu = if daemon_cpu == 0 { last } else { 0 };
    println!(
        "\n## 1c. Wake-up traces, daemon (CPU {daemon_cpu}) and cyclictest (CPU {ct_cpu}) at once, SCHED_FIFO 80, 1 kHz, {seconds} s"
    );
    if last == 0 || daemon_cpu > last {
        println!("needs two CPUs, the daemon's among them: not run");
        return;
    }
    let ct_affinity = format!("-a{ct_cpu}");
    let cfg = fifo_config_on(dir, "traces", 1000, daemon_cpu);
    let mcap = dir.join("traces.mcap");
    let started = unix_ns();
    let child = Command::new("cyclictest")
        .args([
            "-m",
            "-p80",
            "--policy=fifo",
            "-t1",
            &ct_affinity,
            "-i1000",
            "-v",
        ])
        .arg(format!("-D{seconds}"))
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn();
    let Ok(child) = child else {
        println!("cyclictest not run: install rt-tests");
        return;
    };
    let v = run(&cfg, &mcap, "realtime", seconds as f64);
    let out = child.wait_with_output().expect("cyclictest");
    // cyclictest -v: "thread: sample: latency" per wake-up.
    let ct: Vec<(f64, f64)> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|l| {
            let mut it = l.split(':').map(str::trim);
            let (_, k, lat) = (
                it.next()?,
                it.next()?.parse::<f64>().ok()?,
                it.next()?.parse::<f64>().ok()?,
            );
            Some((k * 1e-3, lat))
        })
        .collect();
    let back = read_messages(&std::fs::read(&mcap).expect("daemon MCAP")).expect("MCAP");
    let dm: Vec<(f64, f64)> = back
        .messages
        .iter()
        .filter(|(t, _, _)| t == "/loop/timing")
        .filter_map(|(_, ns, json)| {
            let j: Value = serde_json::from_str(json).ok()?;
            Some((
                (ns.saturating_sub(started)) as f64 * 1e-9,
                j["wake_latency_us"].as_f64()?,
            ))
        })
        .collect();
    let max = |s: &[(f64, f64)]| s.iter().map(|p| p.1).fold(0.0, f64::max);
    let over = |s: &[(f64, f64)], us: f64| s.iter().filter(|p| p.1 > us).count();
    let pct = |s: &[(f64, f64)], q: f64| {
        let mut v: Vec<f64> = s.iter().map(|p| p.1).collect();
        v.sort_by(f64::total_cmp);
        v.get(((q * v.len() as f64).ceil() as usize).saturating_sub(1))
            .copied()
            .unwrap_or(f64::NAN)
    };
    println!("| | wake-ups | p50 | p99 | > 200 us | > 500 us | > 1000 us (a period) | max |");
    println!("|---|---|---|---|---|---|---|---|");
    for (name, s) in [("daemon", &dm), ("cyclictest", &ct)] {
        println!(
            "| {name} | {} | {:.0} us | {:.0} us | {} | {} | {} | {:.0} us |",
            s.len(),
            pct(s, 0.5),
            pct(s, 0.99),
            over(s, 200.0),
            over(s, 500.0),
            over(s, 1000.0),
            max(s)
        );
    }
    println!("p99 ratio {:.2}", pct(&dm, 0.99) / pct(&ct, 0.99));
    println!(
        "daemon: missed feedback {}, overruns {}",
        v["missed_feedback"], v["overruns"]
    );
    let out_dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../target/bench");
    std::fs::create_dir_all(&out_dir).expect("target/bench");
    let mut csv = String::from("source,t_s,wake_latency_us\n");
    for (name, s) in [("daemon", &dm), ("cyclictest", &ct)] {
        for (t, l) in s.iter() {
            csv.push_str(&format!("{name},{t:.6},{l:.1}\n"));
        }
    }
    std::fs::write(out_dir.join("rt-traces.csv"), csv).expect("write CSV");
    if let Err(e) = draw_traces(
        &out_dir.join("rt-traces.png"),
        &dm,
        &ct,
        seconds as f64,
        (daemon_cpu, ct_cpu),
    ) {
        println!("(no figure: {e})");
    } else {
        println!("figure: target/bench/rt-traces.png, series: target/bench/rt-traces.csv");
    }
}

/// The two wake-up series, one above the other, on a log latency axis with the period
/// marked.
fn draw_traces(
    path: &Path,
    daemon: &[(f64, f64)],
    cyclictest: &[(f64, f64)],
    seconds: f64,
    cpus: (usize, usize),
) -> Result<(), Box<dyn std::error::Error>> {
    use plotters::prelude::*;
    hil_workbench::plot::font()?;
    let root = BitMapBackend::new(path, (1400, 800)).into_drawing_area();
    root.fill(&WHITE)?;
    let panels = root.split_evenly((2, 1));
    for (area, (name, s, x, colour)) in panels.iter().zip([
        (
            format!("hil-daemon cycle thread (SCHED_FIFO 80, CPU {})", cpus.0),
            daemon,
            "t [s]",
            BLUE,
        ),
        (
            format!(
                "cyclictest (SCHED_FIFO 80, CPU {}), the same minute",
                cpus.1
            ),
            cyclictest,
            "sample number x 1 ms [s]",
            RED,
        ),
    ]) {
        let mut chart = ChartBuilder::on(area)
            .caption(&name, ("sans-serif", 22))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(70)
            .build_cartesian_2d(0f64..seconds, (1f64..20_000f64).log_scale())?;
        chart
            .configure_mesh()
            .x_desc(x)
            .y_desc("wake-up latency [us]")
            .draw()?;
        chart.draw_series(
            s.iter()
                .map(|&(t, l)| Circle::new((t, l.max(1.0)), 1, colour.filled())),
        )?;
        chart.draw_series(LineSeries::new(
            [(0.0, 1000.0), (seconds, 1000.0)],
            BLACK.stroke_width(1),
        ))?;
    }
    root.present()?;
    Ok(())
}

/// Bus time the model charges for every frame of a run (the embedded emulator sees them
/// all), between the first and the last SYNC \[s\]; and the count of SYNCs.
fn bus_time(emulator_mcap: &Path, bitrate: f64) -> (f64, u64) {
    let back = read_messages(&std::fs::read(emulator_mcap).expect("emulator MCAP")).expect("MCAP");
    let mut bits = 0u64;
    let mut syncs = 0u64;
    for (topic, _, json) in &back.messages {
        if topic != "/emulator/can/rx" && topic != "/emulator/can/tx" {
            continue;
        }
        let v: Value = serde_json::from_str(json).expect("frame JSON");
        let Some(frame) = v["text"].as_str().and_then(|t| parse_frame(t).ok()) else {
            continue;
        };
        if frame.standard_id() == Some(0x080) {
            syncs += 1;
        }
        bits += u64::from(frame_bits(&frame, Stuffing::Exact));
    }
    (bits as f64 / bitrate, syncs)
}

fn rate(dir: &Path) {
    println!("\n## 2. Rate against the bus limit, asap, in-process wire model at 1 Mbit/s");
    // The default PDO profile per cycle: SYNC (0 bytes), RPDO1 (4), TPDO1 (8), TPDO2 (4).
    let frames = [0usize, 4, 8, 4].map(|n| can_protocol::CanFrame::standard(0x181, &vec![0u8; n]));
    let per_cycle = |s: Stuffing| -> u32 { frames.iter().map(|fr| frame_bits(fr, s)).sum() };
    let (lo, hi) = (per_cycle(Stuffing::None), per_cycle(Stuffing::WorstCase));
    let cfg = config(
        dir,
        "paper-exp2",
        "rate",
        "[bus]\nwire_model = true\nbitrate = 1000000\n",
    );
    let mcap = dir.join("rate.mcap");
    let v = run(&cfg, &mcap, "asap", 10.0);
    let cycles = f(&v["cycles"]);
    let wall = f(&v["loop_wall_s"]);
    let achieved = cycles / wall;
    let emu = dir.join("rate-emulator.mcap");
    let (busy_s, syncs) = bus_time(&emu, 1e6);
    let model_limit = syncs as f64 / busy_s;
    println!("| figure | value |");
    println!("|---|---|");
    println!("| bits per cycle, unstuffed / worst-case stuffed | {lo} / {hi} |");
    println!(
        "| theoretical max, unstuffed / worst case | {:.0} / {:.0} cycles/s |",
        1e6 / f64::from(lo),
        1e6 / f64::from(hi)
    );
    println!(
        "| the model's limit for this run's frames (exact stuffing, heartbeats and SDO included) | {model_limit:.0} cycles/s |"
    );
    println!("| achieved | {achieved:.0} cycles/s ({cycles} cycles in {wall:.3} s) |");
    println!(
        "| achieved / model limit | {:.1} % |",
        100.0 * achieved / model_limit
    );
}

fn sweep(dir: &Path, seconds: u64) {
    println!(
        "\n## 2b. Highest realtime rate with zero missed feedback and zero overruns, {seconds} s each"
    );
    println!("| period | missed | overruns | wake p99 | verdict |");
    println!("|---|---|---|---|---|");
    for period_us in [1000u32, 500, 250, 125] {
        let cfg = config(dir, "paper-exp2", &format!("sweep{period_us}"), RECORD);
        let text = std::fs::read_to_string(&cfg)
            .expect("config")
            .replace("period_us = 1000", &format!("period_us = {period_us}"));
        std::fs::write(&cfg, text).expect("write config");
        let v = run(&cfg, &dir.join("sweep.mcap"), "realtime", seconds as f64);
        let clean =
            v["missed_feedback"] == 0 && v["overruns"] == 0 && v["stop_cause"] == "duration";
        println!(
            "| {period_us} us | {} | {} | {:.0} us | {} |",
            v["missed_feedback"],
            v["overruns"],
            f(&v["timing_us"]["wake_latency"]["p99"]),
            if clean { "held" } else { "not held" }
        );
        if !clean {
            break;
        }
    }
}

/// The physics alone: the config's plant under its controller, one period of command
/// delay, no bus, drive or records; 60 s simulated. Returns (wall s, events).
fn physics_alone(name: &str, method: Method) -> (f64, usize) {
    let cfg = Config::load(Path::new(&format!("{CONFIGS}/{name}.toml"))).expect("config");
    let gains = gains_of(&cfg).expect("design");
    let d = &cfg.drive;
    let drive_max = f64::from(d.rated_torque_mnm) * f64::from(d.max_torque_permille) * 1e-6;
    let limit = cfg
        .limits
        .torque_limit_nm
        .unwrap_or(drive_max)
        .min(drive_max);
    let e = &cfg.emulator;
    let integrator = IntegratorConfig {
        method,
        ..e.integrator
    };
    let mut plant = Plant::with_initial(cfg.plant, e.load_friction, integrator, e.initial);
    let mut ctl = Controller::new(gains, limit);
    let period = cfg.cycle.period_s();
    let cycles = (60.0 / period).round() as u64;
    let (mut pending, mut events) = (0.0, 0);
    let start = Instant::now();
    for k in 0..cycles {
        let t = k as f64 * period;
        plant.advance_to(t);
        plant.set_torque(pending);
        let s = plant.truth();
        let m = Measurement {
            q_m: s.q_m,
            qdot_m: s.qdot_m,
        };
        pending = ctl.step(reference(&cfg.reference, t), m, period).command_nm;
        events += plant.events().len();
        plant.take_events();
    }
    plant.advance_to(60.0);
    (start.elapsed().as_secs_f64(), black_box(events))
}

fn speed(dir: &Path) {
    println!("\n## 3. Emulation speed, sync clock, in-process, 60 s simulated");
    println!(
        "| experiment | physics alone | integrator | wall | per simulated s | simulated / wall | events |"
    );
    println!("|---|---|---|---|---|---|---|");
    for name in ["paper-exp1", "paper-exp2"] {
        for (method, label) in [
            (Method::Taylor, "Taylor order 16 (default)"),
            (Method::Adaptive, "Dormand-Prince 5(4)"),
            (Method::Rk4, "RK4 0.1 ms"),
        ] {
            let (wall, events) = physics_alone(name, method);
            println!(
                "| {name} | plant + controller | {label} | {:.1} ms | {:.0} us | {:.0}x | {events} |",
                wall * 1e3,
                wall / 60.0 * 1e6,
                60.0 / wall
            );
        }
    }
    println!();
    // The cycle loop can end with records still queued for the writers: a run's speed is
    // simulated time over the wall until both MCAPs are written whole.
    println!(
        "| experiment | pace | logging | loop wall | to MCAPs finished | simulated / wall | records dropped |"
    );
    println!("|---|---|---|---|---|---|---|");
    // Exp1's lockstep cycle without records, for the writers' floor.
    let mut cycle_s = f64::NAN;
    for name in ["paper-exp1", "paper-exp2"] {
        for pace in ["asap", "lockstep"] {
            for (label, logging) in [
                ("on", "cycle_records = true"),
                ("on, frames off", "frames = false"),
                // What a sweep's runs log.
                (
                    "on, frames off, uncompressed",
                    "frames = false\ncompression = \"none\"",
                ),
                ("off", "cycle_records = false"),
            ] {
                let cfg = config(
                    dir,
                    name,
                    &format!("speed-{}", label.len()),
                    &format!("[logging]\n{logging}\n"),
                );
                let v = run(&cfg, &dir.join("speed.mcap"), pace, 60.0);
                let sim = f(&v["cycles"]) * 1e-3;
                let (wall, done) = (f(&v["loop_wall_s"]), f(&v["logs_finished_wall_s"]));
                if (name, pace, label) == ("paper-exp1", "lockstep", "off") {
                    cycle_s = wall;
                }
                println!(
                    "| {name} | {pace} | {label} | {wall:.3} s | {done:.3} s | {:.0}x | {} |",
                    sim / done,
                    v["mcap_dropped"]
                );
            }
        }
    }
    // What the writers alone take for a logged run's messages: the bound on any logged run.
    let cfg = config(dir, "paper-exp1", "floor", "[logging]\nframes = false\n");
    let v = run(&cfg, &dir.join("floor-run.mcap"), "lockstep", 60.0);
    floor::writer_floor(
        dir,
        &dir.join("floor-run.mcap"),
        &dir.join("floor-run-emulator.mcap"),
        f(&v["cycles"]) * 1e-3,
        cycle_s,
    );
}

fn cost(dir: &Path, seconds: u64) {
    println!("\n## 4. Cost of running, realtime 1 kHz, {seconds} s, in-process");
    println!(
        "| logging | cycle thread | emulator thread | whole process | MCAP bytes/cycle (daemon + emulator) |"
    );
    println!("|---|---|---|---|---|");
    for records in [true, false] {
        let cfg = config(
            dir,
            "paper-exp2",
            &format!("cost-{records}"),
            &format!("{RECORD}[logging]\ncycle_records = {records}\n"),
        );
        let mcap = dir.join(format!("cost-{records}.mcap"));
        let v = run(&cfg, &mcap, "realtime", seconds as f64);
        // Realtime: simulated time is wall time.
        let sim = f(&v["loop_wall_s"]);
        let pct = |cpu: f64| 100.0 * cpu / sim;
        let size = |p: &Path| std::fs::metadata(p).map_or(0, |m| m.len());
        let bytes = size(&mcap) + size(&dir.join(format!("cost-{records}-emulator.mcap")));
        println!(
            "| {} | {:.2} % of a core | {:.2} % | {:.2} % | {:.0} |",
            if records { "on" } else { "off" },
            pct(f(&v["cpu_s"]["cycle_thread"])),
            pct(f(&v["cpu_s"]["emulator_thread"])),
            pct(f(&v["cpu_s"]["process"])),
            bytes as f64 / f(&v["cycles"])
        );
    }
}

/// Wall time and peak RSS of `hil-daemon ARGS` (its output discarded).
fn wall_and_peak_rss(args: &[&std::ffi::OsStr]) -> (f64, f64) {
    let t0 = Instant::now();
    // Waited for by wait4 below, which std's Child does not know of: wait4 gives the
    // child's own peak RSS.
    #[allow(clippy::zombie_processes)]
    let child = Command::new(DAEMON)
        .args(args)
        .stdout(std::process::Stdio::null())
        .spawn()
        .expect("start hil-daemon");
    let mut status = 0;
    // SAFETY: an all-zero rusage is a valid value for wait4 to fill in.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    // SAFETY: waits for our own child, whose pid std just gave us, and fills two locals.
    let pid = unsafe { libc::wait4(child.id() as libc::pid_t, &mut status, 0, &mut usage) };
    let wall = t0.elapsed().as_secs_f64();
    assert!(
        pid > 0 && libc::WIFEXITED(status) && libc::WEXITSTATUS(status) == 0,
        "hil-daemon {args:?} failed (status {status})"
    );
    // ru_maxrss is in KiB on Linux.
    (wall, usage.ru_maxrss as f64 / 1024.0)
}

/// Reading a run back: `analyze` (with and without the plot) and `export` of a 60 s
/// lockstep run of experiment 1 with every record logged.
fn readers(dir: &Path) {
    println!("\n## 3h. Reading a 60 s run back (paper-exp1, lockstep, every record logged)");
    let cfg = PathBuf::from(format!("{CONFIGS}/paper-exp1.toml"));
    let mcap = dir.join("readers.mcap");
    let v = run(&cfg, &mcap, "lockstep", 60.0);
    let emu = PathBuf::from(v["emulator_mcap"].as_str().expect("the emulator's MCAP"));
    let size = |p: &Path| std::fs::metadata(p).map_or(0.0, |m| m.len() as f64 / 1e6);
    println!(
        "{} cycles; daemon MCAP {:.1} MB ({} messages), emulator MCAP {:.1} MB",
        v["cycles"],
        size(&mcap),
        v["mcap_messages"],
        size(&emu)
    );
    println!("| command | wall | peak RSS |");
    println!("|---|---|---|");
    let (png, csv) = (dir.join("readers.png"), dir.join("readers-csv"));
    let os = |s: &'static str| std::ffi::OsStr::new(s);
    for (what, args) in [
        (
            "analyze RUN EMU --json",
            vec![
                os("analyze"),
                mcap.as_os_str(),
                emu.as_os_str(),
                os("--json"),
            ],
        ),
        (
            "analyze RUN EMU --plot PNG",
            vec![
                os("analyze"),
                mcap.as_os_str(),
                emu.as_os_str(),
                os("--plot"),
                png.as_os_str(),
            ],
        ),
        (
            "export RUN EMU --csv DIR",
            vec![
                os("export"),
                mcap.as_os_str(),
                emu.as_os_str(),
                os("--csv"),
                csv.as_os_str(),
            ],
        ),
    ] {
        let (wall, rss) = wall_and_peak_rss(&args);
        println!("| {what} | {wall:.2} s | {rss:.1} MB |");
    }
}

fn main() {
    // `cargo bench` passes `--bench`; filters are not used here.
    let seconds = env_u64("HIL_BENCH_SECONDS", 60);
    let repeats = env_u64("HIL_BENCH_REPEATS", 2);
    let only = std::env::var("HIL_BENCH_ONLY").unwrap_or_default();
    for o in only.split(',').filter(|o| !o.is_empty()) {
        assert!(
            SECTIONS.contains(&o),
            "HIL_BENCH_ONLY: unknown section {o:?} (one of {})",
            SECTIONS.join(", ")
        );
    }
    let want = |s: &str| only.is_empty() || only.split(',').any(|o| o == s);
    let dir = scratch();
    println!("# hil-can system benchmarks ({seconds} s realtime runs)");
    if want("latency") {
        latency(&dir, seconds, repeats);
    }
    if want("fifo") {
        fifo(&dir, env_u64("HIL_BENCH_FIFO_SECONDS", 20));
    }
    if want("traces") {
        let last = std::thread::available_parallelism().map_or(1, |n| n.get()) as u64 - 1;
        // HIL_BENCH_TRACES_CPU: the daemon's CPU (cyclictest takes CPU 0, or the last
        // when the daemon has 0): swapping them tells a noisy core from a noisy program.
        let cpu = match std::env::var("HIL_BENCH_TRACES_CPU") {
            Err(_) => last,
            Ok(v) => v
                .parse::<u64>()
                .unwrap_or_else(|_| panic!("HIL_BENCH_TRACES_CPU={v:?}: expected a CPU number")),
        };
        traces(&dir, env_u64("HIL_BENCH_FIFO_SECONDS", 60), cpu as usize);
    }
    if want("profile") {
        let last = std::thread::available_parallelism().map_or(1, |n| n.get()) - 1;
        if last == 0 {
            println!("\n## 1d. needs two CPUs: not run");
        } else {
            let cfg = fifo_config_on(&dir, "profile", 1000, last);
            profile::profile(&dir, &cfg, env_u64("HIL_BENCH_FIFO_SECONDS", 60), last, 0);
        }
    }
    if want("rate") {
        rate(&dir);
    }
    if want("sweep") {
        sweep(&dir, seconds);
    }
    if want("speed") {
        speed(&dir);
    }
    if want("cost") {
        cost(&dir, seconds);
    }
    if want("readers") {
        readers(&dir);
    }
    let _ = std::fs::remove_dir_all(&dir);
}
