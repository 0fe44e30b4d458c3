//! What the bring-up will do to a drive, decided from what the drive has: the same pure
//! function serves `run` (facts read over SDO) and `check` (facts from the drive's EDS).
//!
//! A real CiA 402 drive is not our emulator (ARCHITECTURE.md, Real drives): objects are missing
//! (maxon's EPOS4 has no 0x1006 and no 0x6072, Nanotec's C5-E no 0x6076, Technosoft's
//! iPOS no 0x1016 and no CST), defaults differ (PDOs event-driven, 2-4 disabled or all
//! enabled), units differ (rpm). The plan takes each fallback and says so; what cannot be
//! worked around makes the drive unusable, with the reason.

use std::collections::{BTreeMap, BTreeSet};

use can_protocol::cia402::{self, Mode};
use can_protocol::cob::{self, NodeId};
use can_protocol::drive_config::DriveConfig;
use can_protocol::drive_config::{IdentityPolicy, VelocitySource, VelocityUnit};
use can_protocol::eds::Eds;
use can_protocol::heartbeat::ConsumerEntry;
use can_protocol::makers::{self, Maker};
use can_protocol::od::Value;
use can_protocol::pdo::{PdoCobId, PdoKind, PdoMapping, transmission};
use can_protocol::profile::{self, SiVelocityUnit, index};
use serde::Serialize;

mod identity;
mod pdos;
mod settle;
mod timing;
mod torque;

/// What is known of one sub-entry of the drive.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct Fact {
    /// Its value (read over SDO, or the EDS's default); `None`: not known before bring-up.
    pub value: Option<i64>,
    /// Writable over SDO; `None`: not known.
    pub writable: Option<bool>,
    /// The least value it takes (the EDS's LowLimit, or learnt from a refused write).
    pub low: Option<i64>,
    /// The greatest value it takes (the EDS's HighLimit, or learnt from a refused write).
    pub high: Option<i64>,
}

/// The sub-entries the plan looks at, and what is known of each. An entry not in the map
/// is absent from the drive.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct DriveFacts {
    /// Present entries.
    pub entries: BTreeMap<(u16, u8), Fact>,
    /// Where the facts come from (`SDO`, `EDS <file>`).
    pub source: String,
    /// Read from the drive itself (a value is what it holds now), not from its EDS
    /// (a value is a factory default, possibly one set at commissioning).
    pub from_drive: bool,
}

/// The entries the plan reads (beside the PDO parameters).
pub const QUERIED: [(u16, u8); 20] = [
    (index::DEVICE_TYPE, 0),
    (index::IDENTITY, 1),
    (index::IDENTITY, 2),
    (index::IDENTITY, 3),
    (index::IDENTITY, 4),
    (index::SUPPORTED_MODES, 0),
    (index::CYCLE_PERIOD, 0),
    (index::SYNC_WINDOW, 0),
    (index::INTERPOLATION_PERIOD, 1),
    (index::INTERPOLATION_PERIOD, 2),
    (index::CONSUMER_HEARTBEAT, 0),
    (index::CONSUMER_HEARTBEAT, 1),
    (index::PRODUCER_HEARTBEAT, 0),
    (index::MAX_TORQUE, 0),
    (index::RATED_TORQUE, 0),
    (index::RATED_CURRENT, 0),
    (index::SI_UNIT_VELOCITY, 0),
    (index::TARGET_TORQUE, 0),
    (index::MODES, 0),
    (index::CONTROLWORD, 0),
];

impl DriveFacts {
    /// The facts an EDS (or DCF) gives for `node`: every entry, with its default value
    /// and access.
    pub fn from_eds(eds: &Eds, node: NodeId, source: &str) -> Self {
        let mut entries = BTreeMap::new();
        for o in &eds.objects {
            for e in &o.entries {
                let (low, high) = e.limits(node);
                entries.insert(
                    (o.index, e.sub),
                    Fact {
                        value: eds.value(o.index, e.sub, node).and_then(|v| v.as_i64()),
                        writable: Some(e.access.writable()),
                        low,
                        high,
                    },
                );
            }
        }
        Self {
            entries,
            source: source.to_owned(),
            from_drive: false,
        }
    }

    /// True if the drive has `index:sub`.
    pub fn has(&self, index: u16, sub: u8) -> bool {
        self.entries.contains_key(&(index, sub))
    }

    /// The known value of `index:sub`.
    pub fn value(&self, index: u16, sub: u8) -> Option<i64> {
        self.entries.get(&(index, sub)).and_then(|f| f.value)
    }

    fn writable(&self, index: u16, sub: u8) -> Option<bool> {
        self.entries.get(&(index, sub)).and_then(|f| f.writable)
    }

    /// The drive's maker's units (by 0x1018:01 vendor ID and :02 product code), else the
    /// profile's.
    pub fn maker(&self) -> &'static Maker {
        let id = |sub| self.value(index::IDENTITY, sub).map(|v| v as u32);
        makers::units_of(id(1), id(2))
    }

    /// The PDO numbers the drive has (their communication parameter's sub 1 present).
    pub fn pdo_numbers(&self, kind: PdoKind) -> Vec<u16> {
        (1..=512u16)
            .filter(|n| self.has(kind.comm_index(*n), 1))
            .collect()
    }
}

/// One SDO write of the plan.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct PlannedWrite {
    /// Index.
    pub index: u16,
    /// Sub-index.
    pub sub: u8,
    /// The value.
    #[serde(serialize_with = "value_text")]
    pub value: Value,
    /// Why.
    pub why: String,
}

fn value_text<S: serde::Serializer>(v: &Value, s: S) -> Result<S::Ok, S::Error> {
    s.serialize_str(&show(v))
}

/// A value as the log and the reports print it.
pub fn show(v: &Value) -> String {
    match v {
        Value::VisibleString(t) => format!("\"{t}\""),
        v => match (v.as_i64(), v.data_type().is_signed()) {
            (Some(n), true) => n.to_string(),
            (Some(n), false) => format!("0x{n:X}"),
            _ => format!("{v:?}"),
        },
    }
}

/// The scale factors the cycle uses, as the plan settled them.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct DriveScaling {
    /// The torque 0x6071 and 0x6077 refer to (1 000 per mille) \[Nm\].
    pub rated_torque_nm: f64,
    /// Where that comes from, with the unit the drive gives it in.
    pub rated_torque_from: String,
    /// The drive's torque limit [per mille].
    pub max_torque_permille: u16,
    /// 0x606C units per rad/s.
    pub velocity_units_per_rad_s: f64,
    /// The velocity unit, in words.
    pub velocity_unit: String,
    /// The controller's velocity is from position differences.
    pub velocity_from_position: bool,
}

impl DriveScaling {
    /// The config's torque scale: `drive.rated_torque_mnm`, and where it came from.
    fn configs(d: &DriveConfig) -> (f64, String) {
        (
            d.rated_torque_nm(),
            format!("drive.rated_torque_mnm = {}", d.rated_torque_mnm),
        )
    }

    /// Newton-metres per per mille of 0x6071, 0x6072 and 0x6077.
    pub fn nm_per_permille(&self) -> f64 {
        self.rated_torque_nm / 1000.0
    }

    /// The drive's torque limit \[Nm\].
    pub fn max_torque_nm(&self) -> f64 {
        self.nm_per_permille() * f64::from(self.max_torque_permille)
    }

    /// The torque scale and limit in SI units, as `check`, `probe` and the bring-up log
    /// say them: `0.000513 Nm per per mille (0x6076 = 512871 uNm), limit 3000 per mille =
    /// 1.539 Nm`.
    pub fn torque_words(&self) -> String {
        format!(
            "{} Nm per per mille ({}), limit {} per mille = {} Nm",
            significant(self.nm_per_permille()),
            self.rated_torque_from,
            self.max_torque_permille,
            significant(self.max_torque_nm())
        )
    }
}

/// `x` with four significant digits, as plain decimals (0.0005129, 1.539, 30.00).
pub fn significant(x: f64) -> String {
    if x == 0.0 || !x.is_finite() {
        return format!("{x}");
    }
    let decimals = (3 - x.abs().log10().floor() as i32).max(0) as usize;
    format!("{x:.decimals$}")
}

/// What the bring-up will do, and what it cannot.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Plan {
    /// Where the facts came from.
    pub source: String,
    /// Writes in pre-operational, in order, each read back.
    pub writes: Vec<PlannedWrite>,
    /// Each fallback taken because an object is missing (or will not take the write).
    pub fallbacks: Vec<String>,
    /// Writes not made: the drive keeps the object read-only and holds the value already.
    pub kept: Vec<String>,
    /// What works, but not as well as it could (the drive cannot watch the master, ...).
    pub warnings: Vec<String>,
    /// What makes the drive unusable, each with its reason; empty: usable.
    pub missing: Vec<String>,
    /// The scale factors.
    pub scaling: DriveScaling,
    /// The drive produces a heartbeat (0x1017) the daemon can watch.
    pub drive_heartbeat: bool,
}

impl Plan {
    /// One more write, `why` it is made.
    fn write(&mut self, index: u16, sub: u8, value: Value, why: &str) {
        self.writes.push(PlannedWrite {
            index,
            sub,
            value,
            why: why.to_owned(),
        });
    }

    /// No missing capability.
    pub fn usable(&self) -> bool {
        self.missing.is_empty()
    }
}

/// What the config asks of the bring-up.
#[derive(Clone, Debug)]
pub struct PlanInput<'a> {
    /// The drive's node.
    pub node: NodeId,
    /// The daemon's node (its heartbeat).
    pub master: NodeId,
    /// `[drive]`.
    pub drive: &'a DriveConfig,
    /// The `[drive]` keys the config sets explicitly (defaults are not a drive's data).
    pub drive_keys: &'a BTreeSet<String>,
    /// The SYNC period \[us\].
    pub period_us: u32,
    /// The daemon produces SYNC.
    pub sync_producer: bool,
    /// 0x1017 \[ms\].
    pub drive_heartbeat_ms: u16,
    /// The daemon's heartbeat \[ms\]; the drive's consumer waits 3x.
    pub master_heartbeat_ms: u16,
}

/// The PDO set the daemon maps: (kind, number, mapping), from can-protocol's profile.
pub fn pdo_set() -> [(PdoKind, u16, PdoMapping); 3] {
    [
        (PdoKind::Receive, 1, profile::rpdo1()),
        (PdoKind::Transmit, 1, profile::tpdo1()),
        (PdoKind::Transmit, 2, profile::tpdo2()),
    ]
}

fn cob_for(kind: PdoKind, n: u16, node: NodeId) -> u16 {
    match kind {
        PdoKind::Receive => cob::rpdo(n as u8, node),
        PdoKind::Transmit => cob::tpdo(n as u8, node),
    }
}

/// Decides the bring-up for a drive with these facts: one pure function per concern, in
/// the order the writes are made.
pub fn plan(input: &PlanInput<'_>, facts: &DriveFacts) -> Plan {
    let (rated_torque_nm, rated_torque_from) = DriveScaling::configs(input.drive);
    let mut p = Plan {
        source: facts.source.clone(),
        writes: Vec::new(),
        fallbacks: Vec::new(),
        kept: Vec::new(),
        warnings: Vec::new(),
        missing: Vec::new(),
        scaling: DriveScaling {
            rated_torque_nm,
            rated_torque_from,
            max_torque_permille: input.drive.max_torque_permille,
            velocity_units_per_rad_s: input.drive.velocity_scale(),
            velocity_unit: String::new(),
            velocity_from_position: input.drive.velocity_feedback == VelocitySource::Position,
        },
        drive_heartbeat: true,
    };

    identity::identity(input, facts, &mut p);
    identity::modes(facts, &mut p);
    torque::torque_scale(input, facts, &mut p);
    torque::torque_limit(input, facts, &mut p);
    torque::velocity(input, facts, &mut p);
    torque::target_torque(facts, &mut p);
    pdos::pdos(input, facts, &mut p);
    timing::sync_period(input, facts, &mut p);
    timing::sync_window(input, facts, &mut p);
    timing::heartbeats(input, facts, &mut p);
    identity::mode(facts, &mut p);
    settle::settle(input, facts, &mut p);
    p
}

#[cfg(test)]
mod tests;
