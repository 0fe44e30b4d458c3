//! `hil-daemon check`: will this drive run this config? Offline, from the drive's EDS: the
//! bring-up's plan for it (every write, fallback and missing capability), and the PDO
//! set's bus load at the configured period and bit rate; with the configs of the other
//! axes on the same bus (`--beside`), their load added and the setup of the axes checked
//! together (one SYNC producer, one period, a node-ID of its own for each drive and each
//! daemon).

use can_protocol::bus::wire;
use can_protocol::cob::NodeId;
use can_protocol::eds::Eds;
use can_protocol::{CanFrame, CanId};
use serde::Serialize;

use crate::Config;
use crate::drive_plan::{self, DriveFacts, Plan};

/// The bus time of one cycle of the daemon's PDO set.
#[derive(Clone, Debug, Serialize)]
pub struct BusLoad {
    /// Bit rate [bit/s].
    pub bitrate: u32,
    /// Cycle period \[us\].
    pub period_us: u32,
    /// Frames per cycle: SYNC, RPDO1, TPDO1, TPDO2.
    pub frames_per_cycle: usize,
    /// Bits per cycle without stuffing (heartbeats averaged in).
    pub bits_per_cycle: f64,
    /// Bits per cycle with worst-case stuffing.
    pub bits_per_cycle_worst: f64,
    /// Fraction of the bus, unstuffed.
    pub load: f64,
    /// Fraction of the bus, worst case.
    pub load_worst: f64,
    /// The fastest cycle the bus carries, worst case \[Hz\].
    pub max_rate_hz_worst: f64,
}

/// The bus load of the PDO set (and both heartbeats) at `period_us` and `bitrate`.
pub fn bus_load(cfg: &Config, bitrate: u32) -> BusLoad {
    let data = |n: usize| {
        CanFrame::new(CanId::Standard(0x181), &[0x55; 8][..n])
            .unwrap_or_else(|_| CanFrame::standard(0x181, &[]))
    };
    let per_cycle: Vec<CanFrame> = [0usize, 4, 8, 4].into_iter().map(data).collect();
    let period_s = cfg.cycle.period_s();
    let hb = data(1);
    let hb_per_cycle = period_s
        * 1000.0
        * (1.0 / f64::from(cfg.limits.drive_heartbeat_ms)
            + 1.0 / f64::from(cfg.limits.master_heartbeat_ms));
    let sum = |f: fn(&CanFrame) -> u32| -> f64 {
        per_cycle.iter().map(|x| f64::from(f(x))).sum::<f64>() + hb_per_cycle * f64::from(f(&hb))
    };
    let bits = sum(wire::unstuffed_bits);
    let worst = sum(wire::worst_case_bits);
    let capacity = f64::from(bitrate) * period_s;
    BusLoad {
        bitrate,
        period_us: cfg.cycle.period_us,
        frames_per_cycle: per_cycle.len(),
        bits_per_cycle: bits,
        bits_per_cycle_worst: worst,
        load: bits / capacity,
        load_worst: worst / capacity,
        max_rate_hz_worst: f64::from(bitrate) / worst,
    }
}

/// Another axis's daemon on the same bus (`check --beside`): its config, and the file it
/// came from, for messages.
#[derive(Clone, Debug)]
pub struct Beside {
    /// The config file.
    pub file: String,
    /// Its config.
    pub config: Config,
}

/// The bus shared with the other axes: every axis's PDOs and heartbeats, and SYNC once for
/// its producer.
#[derive(Clone, Debug, Serialize)]
pub struct SharedBus {
    /// Axes on the bus, this one included.
    pub axes: usize,
    /// Bits per second without stuffing.
    pub bits_per_s: f64,
    /// Bits per second with worst-case stuffing.
    pub bits_per_s_worst: f64,
    /// Fraction of the bus, unstuffed.
    pub load: f64,
    /// Fraction of the bus, worst case.
    pub load_worst: f64,
}

/// The load of `axes` together on a bus at `bitrate`: each axis's PDO set and heartbeats
/// at its own period ([`bus_load`]), its SYNC only where it produces it.
pub fn shared_bus(axes: &[&Config], bitrate: u32) -> SharedBus {
    let sync = CanFrame::standard(0x080, &[]);
    let (mut bits, mut worst) = (0.0, 0.0);
    for cfg in axes {
        let b = bus_load(cfg, bitrate);
        let (s, sw) = if cfg.cycle.sync_producer {
            (0.0, 0.0)
        } else {
            (
                f64::from(wire::unstuffed_bits(&sync)),
                f64::from(wire::worst_case_bits(&sync)),
            )
        };
        let per_s = 1.0 / cfg.cycle.period_s();
        bits += (b.bits_per_cycle - s) * per_s;
        worst += (b.bits_per_cycle_worst - sw) * per_s;
    }
    SharedBus {
        axes: axes.len(),
        bits_per_s: bits,
        bits_per_s_worst: worst,
        load: bits / f64::from(bitrate),
        load_worst: worst / f64::from(bitrate),
    }
}

/// What is wrong with the axis of `cfg` (from `file`) and `beside` together on one bus,
/// each naming the key and the files: none or two SYNC producers, a follower at another
/// period than the producer's, two drives or two daemons on one node-ID, two bit rates.
pub fn shared_setup(cfg: &Config, file: &str, beside: &[Beside]) -> Vec<String> {
    let all: Vec<(&str, &Config)> = std::iter::once((file, cfg))
        .chain(beside.iter().map(|b| (b.file.as_str(), &b.config)))
        .collect();
    let mut wrong = Vec::new();
    let producers: Vec<(&str, &Config)> = all
        .iter()
        .copied()
        .filter(|(_, c)| c.cycle.sync_producer)
        .collect();
    match producers.as_slice() {
        [] => wrong.push(
            "no axis on the bus produces SYNC (cycle.sync_producer = false in each): one of them must".into(),
        ),
        [(p_file, p)] => {
            for (a_file, a) in all.iter().filter(|(_, c)| !c.cycle.sync_producer) {
                if a.cycle.period_us != p.cycle.period_us {
                    wrong.push(format!(
                        "{a_file} follows the SYNC of {p_file} every {} us, with cycle.period_us = {}: the period its gains are for must be the producer's",
                        p.cycle.period_us, a.cycle.period_us
                    ));
                }
            }
        }
        many => wrong.push(format!(
            "{} SYNC producers on one bus ({}): exactly one, the others cycle.sync_producer = false",
            many.len(),
            many.iter().map(|(f, _)| *f).collect::<Vec<_>>().join(", ")
        )),
    }
    for (i, &(a_file, x)) in all.iter().enumerate() {
        for &(b_file, y) in &all[i + 1..] {
            if x.drive.node_id == y.drive.node_id {
                wrong.push(format!(
                    "drive.node_id = {} in {a_file} and in {b_file}: each drive a node-ID of its own",
                    x.drive.node_id
                ));
            }
            if x.bus.master_node_id == y.bus.master_node_id {
                wrong.push(format!(
                    "bus.master_node_id = {} in {a_file} and in {b_file}: each drive watches its daemon's heartbeat by that node-ID, and would not notice its daemon's loss while the other beats",
                    x.bus.master_node_id
                ));
            }
            for (m, d, file) in [(x, y, b_file), (y, x, a_file)] {
                if m.bus.master_node_id == d.drive.node_id {
                    wrong.push(format!(
                        "bus.master_node_id = {} is the node-ID of the drive of {file}",
                        m.bus.master_node_id
                    ));
                }
            }
            if x.bus.bitrate != y.bus.bitrate {
                wrong.push(format!(
                    "bus.bitrate = {} in {a_file} and {} in {b_file}: one bus, one bit rate",
                    x.bus.bitrate, y.bus.bitrate
                ));
            }
        }
    }
    wrong
}

/// What `check` reports.
#[derive(Clone, Debug, Serialize)]
pub struct CheckReport {
    /// The EDS file.
    pub eds: String,
    /// `VendorName` / `ProductName`.
    pub drive: String,
    /// The node id the plan is for.
    pub node: u8,
    /// True: the bring-up can run this config on this drive.
    pub usable: bool,
    /// The plan.
    pub plan: Plan,
    /// The bus load.
    pub bus: BusLoad,
    /// The bus with the other axes (`--beside`) on it too; `None` without them.
    pub shared_bus: Option<SharedBus>,
    /// What the EDS reader tolerated.
    pub eds_warnings: Vec<String>,
}

/// Checks `cfg` (from `file`) against the drive of `eds`, with `beside` the other axes on
/// its bus.
pub fn check(
    cfg: &Config,
    file: &str,
    eds: &Eds,
    eds_name: &str,
    node: NodeId,
    beside: &[Beside],
) -> CheckReport {
    let master = NodeId::new(cfg.bus.master_node_id).unwrap_or(node);
    let facts = DriveFacts::from_eds(eds, node, &format!("EDS {eds_name}"));
    let mut plan = drive_plan::plan(&crate::run::plan_input(cfg, node, master), &facts);
    let bus = bus_load(cfg, cfg.bus.bitrate);
    if bus.load_worst > 1.0 {
        plan.missing.push(format!(
            "the PDO set needs {:.0} % of the bus at {} us and {} bit/s (worst-case stuffing): at most {:.0} Hz",
            bus.load_worst * 100.0,
            cfg.cycle.period_us,
            cfg.bus.bitrate,
            bus.max_rate_hz_worst
        ));
    }
    let shared = (!beside.is_empty()).then(|| {
        let axes: Vec<&Config> = std::iter::once(cfg)
            .chain(beside.iter().map(|b| &b.config))
            .collect();
        let b = shared_bus(&axes, cfg.bus.bitrate);
        if b.load_worst > 1.0 {
            plan.missing.push(format!(
                "the {} axes' PDO sets need {:.0} % of the bus at {} bit/s (worst-case stuffing)",
                b.axes,
                b.load_worst * 100.0,
                cfg.bus.bitrate
            ));
        }
        plan.missing.extend(shared_setup(cfg, file, beside));
        b
    });
    let kbit = cfg.bus.bitrate / 1000;
    let rates = &eds.device_info.baud_rates_kbit;
    if !rates.is_empty() && !rates.contains(&kbit) {
        plan.missing.push(format!(
            "bus.bitrate = {}: the drive's EDS lists {rates:?} kbit/s",
            cfg.bus.bitrate
        ));
    }
    let d = &eds.device_info;
    CheckReport {
        eds: eds_name.to_owned(),
        drive: format!("{} {}", d.vendor_name, d.product_name)
            .trim()
            .to_owned(),
        node: node.get(),
        usable: plan.usable(),
        plan,
        bus,
        shared_bus: shared,
        eds_warnings: eds.warnings.iter().map(ToString::to_string).collect(),
    }
}

/// The report as text.
pub fn render(r: &CheckReport) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let _ = writeln!(s, "drive: {} (node {}, from {})", r.drive, r.node, r.eds);
    let _ = writeln!(
        s,
        "verdict: {}",
        if r.usable { "usable" } else { "NOT usable" }
    );
    for m in &r.plan.missing {
        let _ = writeln!(s, "  missing: {m}");
    }
    let _ = writeln!(
        s,
        "bring-up writes ({}), each read back:",
        r.plan.writes.len()
    );
    for w in &r.plan.writes {
        let _ = writeln!(
            s,
            "  0x{:04X}:{:02X} = {:<12} {}",
            w.index,
            w.sub,
            drive_plan::show(&w.value),
            w.why
        );
    }
    for k in &r.plan.kept {
        let _ = writeln!(s, "kept: {k}");
    }
    for f in &r.plan.fallbacks {
        let _ = writeln!(s, "fallback: {f}");
    }
    for w in &r.plan.warnings {
        let _ = writeln!(s, "warning: {w}");
    }
    let sc = &r.plan.scaling;
    let _ = writeln!(
        s,
        "scaling: torque {}; velocity {} ({} units per rad/s){}",
        sc.torque_words(),
        sc.velocity_unit,
        sc.velocity_units_per_rad_s,
        if sc.velocity_from_position {
            ", controller velocity from position"
        } else {
            ""
        }
    );
    let b = &r.bus;
    let _ = writeln!(
        s,
        "bus: {} frames per {} us cycle, {:.0}-{:.0} bits: {:.1} % of {} bit/s ({:.1} % worst case, at most {:.0} Hz)",
        b.frames_per_cycle,
        b.period_us,
        b.bits_per_cycle,
        b.bits_per_cycle_worst,
        b.load * 100.0,
        b.bitrate,
        b.load_worst * 100.0,
        b.max_rate_hz_worst
    );
    if let Some(b) = &r.shared_bus {
        let _ = writeln!(
            s,
            "bus shared by {} axes: {:.0}-{:.0} bit/s: {:.1} % ({:.1} % worst case)",
            b.axes,
            b.bits_per_s,
            b.bits_per_s_worst,
            b.load * 100.0,
            b.load_worst * 100.0
        );
    }
    for w in &r.eds_warnings {
        let _ = writeln!(s, "EDS: {w}");
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn exp2() -> Config {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/paper-exp2.toml");
        Config::load(std::path::Path::new(path)).unwrap_or_else(|e| panic!("{e}"))
    }

    /// Another axis on `exp2`'s bus, following its SYNC: drive `node`, daemon `master`.
    fn follower(node: u8, master: u8) -> Beside {
        let mut config = exp2();
        config.cycle.sync_producer = false;
        config.drive.node_id = node;
        config.bus.master_node_id = master;
        Beside {
            file: format!("axis{node}.toml"),
            config,
        }
    }

    #[test]
    fn axes_on_one_bus_add_their_pdos_and_heartbeats_and_one_sync() {
        let first = exp2();
        let alone = bus_load(&first, 1_000_000);
        let sync = CanFrame::standard(0x080, &[]);
        let sync_worst = f64::from(wire::worst_case_bits(&sync));
        let sync_bits = f64::from(wire::unstuffed_bits(&sync));
        let second = follower(2, 126);
        let third = follower(3, 125);
        // At 1 kHz a cycle's bits are its bits per millisecond.
        let two = shared_bus(&[&first, &second.config], 1_000_000);
        assert_eq!(two.axes, 2);
        let expected = (2.0 * alone.bits_per_cycle_worst - sync_worst) * 1000.0;
        assert!((two.bits_per_s_worst - expected).abs() < 1e-6, "{two:?}");
        let expected = (2.0 * alone.bits_per_cycle - sync_bits) * 1000.0;
        assert!((two.bits_per_s - expected).abs() < 1e-6, "{two:?}");
        eprintln!(
            "one axis {:.1} %, two {:.1} % worst case",
            alone.load_worst * 100.0,
            two.load_worst * 100.0
        );
        assert!(two.load_worst < 1.0);
        assert!(shared_setup(&first, "axis1.toml", std::slice::from_ref(&second)).is_empty());
        let three = shared_bus(&[&first, &second.config, &third.config], 1_000_000);
        assert!(three.load_worst > 1.0, "{three:?}");
    }

    #[test]
    fn axes_on_one_bus_need_one_sync_producer_one_period_and_node_ids_of_their_own() {
        let first = exp2();
        let wrong = |beside: &[Beside]| shared_setup(&first, "axis1.toml", beside);
        let mut two_producers = follower(2, 126);
        two_producers.config.cycle.sync_producer = true;
        let w = wrong(&[two_producers]);
        assert!(
            w.len() == 1
                && w[0].starts_with("2 SYNC producers on one bus (axis1.toml, axis2.toml)"),
            "{w:?}"
        );
        let mut slower = follower(2, 126);
        slower.config.cycle.period_us = 2000;
        let w = wrong(&[slower]);
        assert!(
            w.len() == 1 && w[0].contains("axis2.toml follows the SYNC of axis1.toml every 1000 us, with cycle.period_us = 2000"),
            "{w:?}"
        );
        let mut same_drive = follower(1, 126);
        same_drive.file = "axis2.toml".into();
        let w = wrong(&[same_drive]);
        assert!(
            w.len() == 1 && w[0].starts_with("drive.node_id = 1 in axis1.toml and in axis2.toml"),
            "{w:?}"
        );
        let w = wrong(&[follower(2, 127)]);
        assert!(
            w.len() == 1
                && w[0].starts_with("bus.master_node_id = 127 in axis1.toml and in axis2.toml"),
            "{w:?}"
        );
        let w = wrong(&[follower(2, 1)]);
        assert!(
            w.len() == 1
                && w[0] == "bus.master_node_id = 1 is the node-ID of the drive of axis1.toml",
            "{w:?}"
        );
        let mut alone = follower(2, 126);
        let mut first_follows = first.clone();
        first_follows.cycle.sync_producer = false;
        alone.config.bus.bitrate = 500_000;
        let w = shared_setup(&first_follows, "axis1.toml", &[alone]);
        assert!(
            w.iter()
                .any(|m| m.starts_with("no axis on the bus produces SYNC")),
            "{w:?}"
        );
        assert!(
            w.iter()
                .any(|m| m
                    .starts_with("bus.bitrate = 1000000 in axis1.toml and 500000 in axis2.toml")),
            "{w:?}"
        );
    }
}
