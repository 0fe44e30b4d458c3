//! On vcan0: the SYNC-to-RPDO turnaround between `hil-daemon` and `plant-emulator` as two
//! processes, beside the kernel's own floor, a frame echoed by a second process on the
//! same interface, in the same run. Needs a vcan interface: `tests/bench.sh` runs it
//! natively where one exists and in the VM otherwise (the figures are then the VM's).
//!
//!   tests/bench.sh --vcan

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use can_protocol::CanFrame;
use can_protocol::bus::{Bus, CanFilter, SocketCanBus};
use hil_daemon::cycle::Stats;
use hil_log::read_messages;
use serde_json::Value;

const DAEMON: &str = env!("CARGO_BIN_EXE_hil-daemon");
const CONFIG: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/paper-exp2.toml");
const PING: u16 = 0x7F0;
const PONG: u16 = 0x7F1;

fn iface() -> String {
    std::env::var("HIL_VCAN_IFACE").unwrap_or_else(|_| "vcan0".to_owned())
}

/// The echo process: answers every PING with a PONG carrying the same bytes.
fn echo() {
    let bus = SocketCanBus::open(&iface()).expect("open");
    bus.set_filters(&[CanFilter::standard(PING)])
        .expect("filter");
    println!("ready");
    loop {
        let Ok(Some(r)) = bus.read_frame_deadline(Instant::now() + Duration::from_secs(5)) else {
            return;
        };
        if r.frame.data() == [0xFF] {
            return;
        }
        bus.write_frame(&CanFrame::standard(PONG, r.frame.data()))
            .expect("write");
    }
}

/// Round trips through the echo process \[us\].
fn echo_round_trips(n: usize) -> Vec<f64> {
    let exe = std::env::current_exe().expect("own path");
    let mut child = Command::new(exe)
        .env("HIL_BENCH_ECHO", "1")
        .stdout(Stdio::piped())
        .spawn()
        .expect("start the echo process");
    let mut line = String::new();
    std::io::BufRead::read_line(
        &mut std::io::BufReader::new(child.stdout.take().expect("stdout")),
        &mut line,
    )
    .expect("echo ready");
    let bus = SocketCanBus::open(&iface()).expect("open");
    bus.set_filters(&[CanFilter::standard(PONG)])
        .expect("filter");
    let mut out = Vec::with_capacity(n);
    for k in 0..n {
        let tag = (k as u32).to_le_bytes();
        let t0 = Instant::now();
        bus.write_frame(&CanFrame::standard(PING, &tag))
            .expect("write");
        match bus.read_frame_deadline(t0 + Duration::from_secs(1)) {
            Ok(Some(r)) if r.frame.data() == tag => {
                out.push(r.timestamp.duration_since(t0).as_secs_f64() * 1e6);
            }
            _ => eprintln!("note: echo {k} lost"),
        }
    }
    let _ = bus.write_frame(&CanFrame::standard(PING, &[0xFF]));
    let _ = child.wait();
    out
}

/// SYNC in to RPDO in, at the drive (from the emulator's MCAP) \[us\].
fn turnaround(emulator_mcap: &Path) -> Vec<f64> {
    let back = read_messages(&std::fs::read(emulator_mcap).expect("MCAP")).expect("MCAP");
    let mut last_sync = None;
    let mut out = Vec::new();
    for (topic, at, json) in &back.messages {
        if topic != "/emulator/can/rx" {
            continue;
        }
        let v: Value = serde_json::from_str(json).expect("JSON");
        match v["id"].as_u64() {
            Some(0x080) => last_sync = Some(*at),
            Some(0x201) => {
                if let Some(s) = last_sync.take() {
                    out.push(at.saturating_sub(s) as f64 / 1e3);
                }
            }
            _ => {}
        }
    }
    out
}

fn main() {
    if std::env::var_os("HIL_BENCH_ECHO").is_some() {
        echo();
        return;
    }
    let dir = std::env::temp_dir().join(format!("hil-bench-vcan-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("scratch");
    let emu_mcap = dir.join("emulator.mcap");
    let emulator_bin = Path::new(DAEMON).with_file_name("plant-emulator");
    let mut emu = Command::new(&emulator_bin)
        .args(["--config", CONFIG, "--iface", &iface(), "--mcap"])
        .arg(&emu_mcap)
        .stderr(Stdio::null())
        .spawn()
        .expect("start plant-emulator (build it: cargo build --release --bins)");
    let out = Command::new(DAEMON)
        .args([
            "run",
            "--config",
            CONFIG,
            "--iface",
            &iface(),
            "--pace",
            "asap",
        ])
        .args(["--duration", "5", "--json", "--mcap"])
        .arg(dir.join("daemon.mcap"))
        .stderr(Stdio::null())
        .output()
        .expect("run hil-daemon");
    let _ = Command::new("kill")
        .args(["-TERM", &emu.id().to_string()])
        .status();
    let _ = emu.wait();
    let v: Value = serde_json::from_slice(&out.stdout).expect("JSON summary");
    let t = Stats::of(turnaround(&emu_mcap));
    let e = Stats::of(echo_round_trips(5000));
    // NaN (printed as such) where a series had no samples.
    let (t50, t99, tn) = (
        t.p50.unwrap_or(f64::NAN),
        t.p99.unwrap_or(f64::NAN),
        t.count,
    );
    let (e50, e99, en) = (
        e.p50.unwrap_or(f64::NAN),
        e.p99.unwrap_or(f64::NAN),
        e.count,
    );
    let kernel = std::fs::read_to_string("/proc/sys/kernel/osrelease").unwrap_or_default();
    println!(
        "\n## 6. On {} (kernel {}{}), asap, 5 s",
        iface(),
        kernel.trim(),
        if std::env::var_os("HIL_IN_VM").is_some() {
            ", inside the TCG VM: the VM's figures"
        } else {
            ""
        }
    );
    println!("| figure | p50 | p99 | samples |");
    println!("|---|---|---|---|");
    println!(
        "| SYNC in to RPDO in, at the drive (daemon + emulator) | {t50:.0} us | {t99:.0} us | {tn} |"
    );
    println!(
        "| SYNC out to feedback in, at the daemon | {:.0} us | {:.0} us | {} |",
        v["timing_us"]["sync_to_feedback"]["p50"]
            .as_f64()
            .unwrap_or(f64::NAN),
        v["timing_us"]["sync_to_feedback"]["p99"]
            .as_f64()
            .unwrap_or(f64::NAN),
        v["timing_us"]["sync_to_feedback"]["count"]
    );
    println!(
        "| echo round trip through a second process (the floor) | {e50:.0} us | {e99:.0} us | {en} |"
    );
    println!(
        "| ratio turnaround / echo | {:.2} | {:.2} | |",
        t50 / e50,
        t99 / e99
    );
    let _ = std::fs::remove_dir_all(&dir);
}
