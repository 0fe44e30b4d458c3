//! `hil-daemon check`: will this drive run this config? Offline, from the drive's EDS: the
//! bring-up's plan for it (every write, fallback and missing capability), and the PDO
//! set's bus load at the configured period and bit rate.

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
    /// What the EDS reader tolerated.
    pub eds_warnings: Vec<String>,
}

/// Checks `cfg` against the drive of `eds`.
pub fn check(cfg: &Config, eds: &Eds, eds_name: &str, node: NodeId) -> CheckReport {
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
    for f in &r.plan.fallbacks {
        let _ = writeln!(s, "fallback: {f}");
    }
    for w in &r.plan.warnings {
        let _ = writeln!(s, "warning: {w}");
    }
    let sc = &r.plan.scaling;
    let _ = writeln!(
        s,
        "scaling: torque per mille of {} mNm, limit {} per mille; velocity {} ({} units per rad/s){}",
        sc.rated_torque_mnm,
        sc.max_torque_permille,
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
    for w in &r.eds_warnings {
        let _ = writeln!(s, "EDS: {w}");
    }
    s
}
