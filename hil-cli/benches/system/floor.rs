//! The MCAP writers' floor: a lockstep run's own messages written again by the product's
//! writer (`hil_log::McapLog`, its channel, thread and MCAP options), with nothing else to
//! do: no cycle, no physics, no serialising (each message is its recorded JSON, copied).
//! It bounds what a logged run can reach on this machine whatever the cycle costs.
//!
//! Two payloads, each compressed (the default) and not: the messages as logged; and each
//! message's numbers and booleans as 8-byte floats, about what a binary encoding (CDR,
//! protobuf) would hold, to bound what one could gain. Each also without `/loop/timing`:
//! the least a run "with cycle records and plant truth" logs.
//!
//! The last column adds the cycle itself (a run without records: the loop's wall, one
//! thread busy) and shares both among the host's cores as if perfectly: no logged run on
//! this host can be faster, whatever the writers' threads and the cycle overlap.

use std::path::Path;
use std::time::Instant;

use hil_log::process::process_cpu_s;
use hil_log::{Channel, Compression, LogRecord, McapLog, Rotation, read_log};
use serde_json::Value;

/// One recorded message, replayed: its payload a slice of one buffer of them all, so the
/// replay allocates and frees nothing per message and reads memory in order.
struct Replay {
    channel: usize,
    at_ns: u64,
    payload: &'static [u8],
}

impl LogRecord for Replay {
    fn channel(&self) -> usize {
        self.channel
    }
    fn log_time_ns(&self) -> u64 {
        self.at_ns
    }
    fn write_json(&self, out: &mut Vec<u8>) -> serde_json::Result<()> {
        out.extend_from_slice(self.payload);
        Ok(())
    }
}

/// The numbers and booleans of a JSON value, in order, each as 8 bytes (an `f64`): about
/// what a binary encoding of the message would hold.
fn scalars(v: &Value, out: &mut Vec<u8>) {
    match v {
        Value::Number(n) => out.extend_from_slice(&n.as_f64().unwrap_or(0.0).to_le_bytes()),
        Value::Bool(b) => out.extend_from_slice(&f64::from(u8::from(*b)).to_le_bytes()),
        Value::Array(a) => a.iter().for_each(|x| scalars(x, out)),
        Value::Object(o) => o.values().for_each(|x| scalars(x, out)),
        Value::Null | Value::String(_) => {}
    }
}

/// One log's messages: its channels (one per topic, in order of first appearance) and the
/// records, `binary` making each payload its numbers as `f64`s, those of `skip` left out.
fn records(mcap: &Path, binary: bool, skip: &[&str]) -> (Vec<Channel>, Vec<Replay>) {
    let back = read_log(mcap).expect("the MCAP of the run");
    let mut topics: Vec<String> = Vec::new();
    let mut all = Vec::new();
    let mut spans = Vec::with_capacity(back.messages.len());
    for (topic, at_ns, json) in back.messages {
        if skip.contains(&topic.as_str()) {
            continue;
        }
        let channel = topics.iter().position(|t| *t == topic).unwrap_or_else(|| {
            topics.push(topic);
            topics.len() - 1
        });
        let start = all.len();
        if binary {
            let v: Value = serde_json::from_str(&json).expect("message JSON");
            scalars(&v, &mut all);
        } else {
            all.extend_from_slice(json.as_bytes());
        }
        spans.push((channel, at_ns, start..all.len()));
    }
    let all: &'static [u8] = Vec::leak(all);
    let out = spans
        .into_iter()
        .map(|(channel, at_ns, span)| Replay {
            channel,
            at_ns,
            payload: &all[span],
        })
        .collect();
    let channels = topics
        .into_iter()
        .map(|t| {
            let topic: &'static str = Box::leak(t.into_boxed_str());
            Channel::with_schema(topic, "hil_can.Replay", serde_json::json!({}))
        })
        .collect();
    (channels, out)
}

/// What [`replay`] measured.
struct Replayed {
    /// From the first message to both logs finished \[s\].
    wall: f64,
    /// Each log's own wall to finished, in the order given \[s\].
    each: Vec<f64>,
    /// Process CPU in `wall` \[s\].
    cpu: f64,
    messages: usize,
    bytes: u64,
}

/// Both logs written at once, each from its own producer thread as in a run (lossless
/// senders, as in lockstep).
fn replay(
    dir: &Path,
    logs: Vec<(Vec<Channel>, Vec<Replay>)>,
    compression: Compression,
) -> Replayed {
    let messages = logs.iter().map(|(_, r)| r.len()).sum();
    let opened: Vec<_> = logs
        .into_iter()
        .enumerate()
        .map(|(i, (channels, recs))| {
            let path = dir.join(format!("floor-{i}.mcap"));
            let log = McapLog::create_with(
                &path,
                channels,
                recs.len() + 16,
                Rotation::default(),
                compression,
            )
            .expect("open the floor MCAP");
            (path, log, recs)
        })
        .collect();
    let (cpu0, t0) = (process_cpu_s(), Instant::now());
    let done: Vec<(u64, f64)> = std::thread::scope(|s| {
        let handles: Vec<_> = opened
            .into_iter()
            .map(|(path, log, recs)| {
                s.spawn(move || {
                    let tx = log.sender().lossless();
                    for r in recs {
                        tx.log(r);
                    }
                    drop(tx);
                    let summary = log.finish().expect("finish the floor MCAP");
                    assert_eq!(summary.error, None, "floor MCAP {}", path.display());
                    let bytes = std::fs::metadata(&path).map_or(0, |m| m.len());
                    (bytes, t0.elapsed().as_secs_f64())
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("producer"))
            .collect()
    });
    Replayed {
        wall: t0.elapsed().as_secs_f64(),
        each: done.iter().map(|&(_, t)| t).collect(),
        cpu: process_cpu_s() - cpu0,
        messages,
        bytes: done.iter().map(|&(b, _)| b).sum(),
    }
}

/// The table: `daemon` and `emulator` are the two MCAPs of one 60 s run, `cycle_s` the
/// loop's wall of the same config without records.
pub fn writer_floor(dir: &Path, daemon: &Path, emulator: &Path, simulated_s: f64, cycle_s: f64) {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    println!();
    println!(
        "| the writers alone, a 60 s exp1 lockstep run's messages (frames off) | messages | MCAP bytes | wall to both finished (daemon's log, emulator's) | process CPU | CPU per message | simulated / wall, if the run did nothing else | at most, with the cycle ({:.1} ms) on {cores} cores |",
        cycle_s * 1e3
    );
    println!("|---|---|---|---|---|---|---|---|");
    for (label, binary, compression) in [
        ("as logged, zstd (the default)", false, Compression::Zstd),
        ("as logged, uncompressed", false, Compression::None),
        (
            "its numbers as f64, zstd (a binary encoding)",
            true,
            Compression::Zstd,
        ),
        ("its numbers as f64, uncompressed", true, Compression::None),
    ] {
        for (also, skip) in [
            ("", &[][..]),
            (", without /loop/timing", &["/loop/timing"][..]),
        ] {
            let logs = vec![
                records(daemon, binary, skip),
                records(emulator, binary, skip),
            ];
            let r = replay(dir, logs, compression);
            println!(
                "| {label}{also} | {} | {} | {:.1} ms ({:.1}, {:.1}) | {:.1} ms | {:.2} us | {:.0}x | {:.0}x |",
                r.messages,
                r.bytes,
                r.wall * 1e3,
                r.each[0] * 1e3,
                r.each[1] * 1e3,
                r.cpu * 1e3,
                r.cpu / r.messages as f64 * 1e6,
                simulated_s / r.wall,
                simulated_s / ((r.cpu + cycle_s) / cores as f64)
            );
        }
    }
}
