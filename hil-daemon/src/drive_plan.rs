//! What the bring-up will do to a drive, decided from what the drive has: the same pure
//! function serves `run` (facts read over SDO) and `check` (facts from the drive's EDS).
//!
//! A real CiA 402 drive is not our emulator (REAL-DRIVES.md): objects are missing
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
use can_protocol::od::Value;
use can_protocol::pdo::{PdoCobId, PdoKind, PdoMapping, transmission};
use can_protocol::profile::{self, SiVelocityUnit, index};
use serde::Serialize;

/// What is known of one sub-entry of the drive.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct Fact {
    /// Its value (read over SDO, or the EDS's default); `None`: not known before bring-up.
    pub value: Option<i64>,
    /// Writable over SDO; `None`: not known.
    pub writable: Option<bool>,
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
pub const QUERIED: [(u16, u8); 19] = [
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
                entries.insert(
                    (o.index, e.sub),
                    Fact {
                        value: eds.value(o.index, e.sub, node).and_then(|v| v.as_i64()),
                        writable: Some(e.access.writable()),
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
    /// The torque 0x6071 and 0x6077 refer to \[mNm\].
    pub rated_torque_mnm: u32,
    /// The drive's torque limit [per mille].
    pub max_torque_permille: u16,
    /// 0x606C units per rad/s.
    pub velocity_units_per_rad_s: f64,
    /// The velocity unit, in words.
    pub velocity_unit: String,
    /// The controller's velocity is from position differences.
    pub velocity_from_position: bool,
}

/// What the bring-up will do, and what it cannot.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Plan {
    /// Where the facts came from.
    pub source: String,
    /// Writes in pre-operational, in order, each read back.
    pub writes: Vec<PlannedWrite>,
    /// Each fallback taken because an object is missing.
    pub fallbacks: Vec<String>,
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

/// Decides the bring-up for a drive with these facts.
pub fn plan(input: &PlanInput<'_>, facts: &DriveFacts) -> Plan {
    let mut p = Plan {
        source: facts.source.clone(),
        writes: Vec::new(),
        fallbacks: Vec::new(),
        warnings: Vec::new(),
        missing: Vec::new(),
        scaling: DriveScaling {
            rated_torque_mnm: input.drive.rated_torque_mnm,
            max_torque_permille: input.drive.max_torque_permille,
            velocity_units_per_rad_s: input.drive.velocity_scale(),
            velocity_unit: String::new(),
            velocity_from_position: input.drive.velocity_feedback == VelocitySource::Position,
        },
        drive_heartbeat: true,
    };
    let w = |p: &mut Plan, index, sub, value, why: &str| {
        p.writes.push(PlannedWrite {
            index,
            sub,
            value,
            why: why.to_owned(),
        })
    };
    let given = |key: &str| input.drive_keys.contains(key);

    // Identity and device type.
    match facts.value(index::DEVICE_TYPE, 0) {
        Some(t) if !cia402::is_cia402_device(t as u32) => p.missing.push(format!(
            "0x1000 device type = 0x{t:08X}: not a CiA 402 drive (profile 0x0192 in the low word)"
        )),
        _ if !facts.has(index::DEVICE_TYPE, 0) => p
            .missing
            .push("0x1000 device type is absent: not a CANopen device".into()),
        _ => {}
    }
    if let Some(e) = &input.drive.expect {
        let checks = [
            (
                "device_type",
                "0x1000",
                facts.value(index::DEVICE_TYPE, 0),
                e.device_type,
            ),
            (
                "vendor_id",
                "0x1018:01",
                facts.value(index::IDENTITY, 1),
                e.vendor_id,
            ),
            (
                "product_code",
                "0x1018:02",
                facts.value(index::IDENTITY, 2),
                e.product_code,
            ),
            (
                "revision",
                "0x1018:03",
                facts.value(index::IDENTITY, 3),
                e.revision,
            ),
        ];
        for (key, object, actual, expected) in checks {
            let Some(expected) = expected else { continue };
            match actual {
                Some(a) if a as u32 == expected => {}
                Some(a) => {
                    let text = format!(
                        "{object} = 0x{a:08X}, drive.expect.{key} = 0x{expected:08X}: not the drive this config was written for"
                    );
                    match e.policy {
                        IdentityPolicy::Warn => p.warnings.push(text),
                        IdentityPolicy::Refuse => p.missing.push(text),
                    }
                }
                None => p.warnings.push(format!(
                    "{object} is not known before bring-up: drive.expect.{key} checked then"
                )),
            }
        }
    }

    // Cyclic synchronous torque.
    if facts.has(index::SUPPORTED_MODES, 0) {
        match facts.value(index::SUPPORTED_MODES, 0) {
            Some(m) if !cia402::supports(m as u32, Mode::CyclicSyncTorque) => p.missing.push(format!(
                "0x6502 supported drive modes = 0x{m:08X}: no cyclic synchronous torque (bit 9 clear)"
            )),
            Some(_) => {}
            None => p.warnings.push(
                "0x6502 has no value in the EDS: read from the drive at bring-up (CST needs bit 9)"
                    .into(),
            ),
        }
    } else {
        p.fallbacks.push(
            "no 0x6502 supported drive modes: mode 10 written to 0x6060 and confirmed through 0x6061"
                .into(),
        );
    }

    // Torque scale.
    match (facts.has(index::RATED_TORQUE, 0), facts.value(index::RATED_TORQUE, 0)) {
        (true, Some(0)) if !facts.from_drive => p.warnings.push(
            "0x6076 motor rated torque is 0 in the EDS (set when the motor is commissioned): read from the drive at bring-up, which stops if it is still 0"
                .into(),
        ),
        (true, Some(0)) => p.missing.push(
            "0x6076 motor rated torque reads 0: the drive's motor data is not set (commission it with the maker's tool)"
                .into(),
        ),
        (true, Some(v)) => {
            p.scaling.rated_torque_mnm = v as u32;
            if given("rated_torque_mnm") && v as u32 != input.drive.rated_torque_mnm {
                p.warnings.push(format!(
                    "0x6076 motor rated torque = {v} mNm, drive.rated_torque_mnm = {}: the drive's value is the scale",
                    input.drive.rated_torque_mnm
                ));
            }
        }
        (true, None) => p
            .warnings
            .push("0x6076 has no value in the EDS: read from the drive at bring-up".into()),
        (false, _) if given("rated_torque_mnm") => p.fallbacks.push(format!(
            "no 0x6076 motor rated torque: drive.rated_torque_mnm = {} mNm is the scale of 0x6071/0x6077",
            input.drive.rated_torque_mnm
        )),
        (false, _) => p.missing.push(
            "no 0x6076 motor rated torque: set drive.rated_torque_mnm to the torque [mNm] the drive's per-mille torque refers to"
                .into(),
        ),
    }
    // Torque limit.
    if facts.has(index::MAX_TORQUE, 0) {
        if let Some(v) = facts.value(index::MAX_TORQUE, 0) {
            p.scaling.max_torque_permille = v.clamp(0, i64::from(u16::MAX)) as u16;
        }
        if let Some(want) = input.drive.write_max_torque_permille {
            match facts.writable(index::MAX_TORQUE, 0) {
                Some(false) => p.warnings.push(format!(
                    "0x6072 max torque is read-only: the drive's limit stays, drive.write_max_torque_permille = {want} is not applied"
                )),
                _ => {
                    w(&mut p, index::MAX_TORQUE, 0, Value::U16(want), "drive.write_max_torque_permille");
                    p.scaling.max_torque_permille = want;
                }
            }
        }
    } else if given("max_torque_permille") {
        p.fallbacks.push(format!(
            "no 0x6072 max torque: drive.max_torque_permille = {} is the daemon's limit (the drive clamps by its own means)",
            input.drive.max_torque_permille
        ));
    } else {
        p.missing.push(
            "no 0x6072 max torque: set drive.max_torque_permille to the drive's torque limit [per mille]"
                .into(),
        );
    }
    let rated_nm = f64::from(p.scaling.rated_torque_mnm) / 1000.0;
    let max_nm = rated_nm * f64::from(p.scaling.max_torque_permille) / 1000.0;
    if p.missing.is_empty() && max_nm < 2.0 {
        p.warnings.push(format!(
            "the torque limit is {max_nm:.2} Nm ({} per mille of {rated_nm} Nm): below about 2 Nm the paper's load (breakaway 1.5 Nm) barely moves; drive.write_max_torque_permille raises it",
            p.scaling.max_torque_permille
        ));
    }

    // Velocity unit.
    velocity(input, facts, &mut p);

    // Target torque 0 before anything can enable the power stage.
    if facts.has(index::TARGET_TORQUE, 0) {
        w(
            &mut p,
            index::TARGET_TORQUE,
            0,
            Value::I16(0),
            "no stale torque at enable",
        );
    } else {
        p.missing
            .push("no 0x6071 target torque: not a cyclic synchronous torque drive".into());
    }

    // PDOs: the daemon's set by the CiA 301 procedure; every other PDO disabled.
    let ours: Vec<(PdoKind, u16)> = pdo_set().iter().map(|(k, n, _)| (*k, *n)).collect();
    for kind in [PdoKind::Receive, PdoKind::Transmit] {
        for n in facts.pdo_numbers(kind) {
            let ci = kind.comm_index(n);
            let cur = PdoCobId::from_u32(facts.value(ci, 1).unwrap_or(0) as u32);
            if !ours.contains(&(kind, n)) && cur.valid {
                w(
                    &mut p,
                    ci,
                    1,
                    Value::U32(cur.invalidated().to_u32()),
                    "not used: disabled",
                );
            }
        }
    }
    for (kind, n, mapping) in pdo_set() {
        let ci = kind.comm_index(n);
        let mi = kind.mapping_index(n);
        let name = match kind {
            PdoKind::Receive => format!("RPDO{n}"),
            PdoKind::Transmit => format!("TPDO{n}"),
        };
        if !facts.has(ci, 1) || !facts.has(mi, 0) {
            p.missing.push(format!(
                "{name} (0x{ci:04X}/0x{mi:04X}) is absent: the cycle needs RPDO1, TPDO1 and TPDO2"
            ));
            continue;
        }
        let cur = PdoCobId::from_u32(facts.value(ci, 1).unwrap_or(0) as u32);
        // Keep bit 30 (RTR) as the drive has it: some drives refuse a change of it.
        let id = PdoCobId {
            valid: true,
            rtr_allowed: cur.rtr_allowed,
            extended: false,
            can_id: cob_for(kind, n, input.node).into(),
        };
        let why = format!("{name} remap");
        w(&mut p, ci, 1, Value::U32(id.invalidated().to_u32()), &why);
        w(&mut p, mi, 0, Value::U8(0), &why);
        for (k, e) in mapping.entries().iter().enumerate() {
            let sub = k as u8 + 1;
            if !facts.has(mi, sub) {
                p.missing.push(format!(
                    "{name} mapping 0x{mi:04X} has no sub-index {sub}: cannot map {} entries",
                    mapping.entries().len()
                ));
            }
            w(&mut p, mi, sub, Value::U32(e.to_u32()), &why);
        }
        w(
            &mut p,
            mi,
            0,
            Value::U8(mapping.entries().len() as u8),
            &why,
        );
        w(&mut p, ci, 2, Value::U8(transmission::SYNC_EVERY), &why);
        if kind == PdoKind::Transmit && facts.has(ci, 5) {
            w(
                &mut p,
                ci,
                5,
                Value::U16(0),
                &format!("{name}: no event timer"),
            );
        }
        w(&mut p, ci, 1, Value::U32(id.to_u32()), &why);
    }

    // SYNC period: 0x1006, and 0x60C2 wherever the drive has it; the drive consumes the
    // SYNC whoever produces it (a follower's period is the producer's, checked at bring-up).
    let has_1006 = facts.has(index::CYCLE_PERIOD, 0);
    let has_60c2 =
        facts.has(index::INTERPOLATION_PERIOD, 1) && facts.has(index::INTERPOLATION_PERIOD, 2);
    if has_1006 {
        w(
            &mut p,
            index::CYCLE_PERIOD,
            0,
            Value::U32(input.period_us),
            "SYNC period",
        );
    }
    if has_60c2 {
        match profile::interpolation_period(input.period_us) {
            Some((v, e)) => {
                w(
                    &mut p,
                    index::INTERPOLATION_PERIOD,
                    1,
                    Value::U8(v),
                    "interpolation period = SYNC period",
                );
                w(
                    &mut p,
                    index::INTERPOLATION_PERIOD,
                    2,
                    Value::I8(e),
                    "interpolation period = SYNC period",
                );
                if !has_1006 {
                    p.fallbacks.push(format!(
                        "no 0x1006 communication cycle period: the SYNC period goes to 0x60C2 as {v} x 10^{e} s"
                    ));
                }
            }
            None => p.warnings.push(format!(
                "cycle.period_us = {} cannot be written to 0x60C2 (UNSIGNED8 value x 10^n s)",
                input.period_us
            )),
        }
    }
    if !has_1006 && !has_60c2 {
        p.warnings
            .push("neither 0x1006 nor 0x60C2: the drive is not told the SYNC period".into());
    }

    // The synchronous window: a drive discards a synchronous RPDO that comes later after
    // SYNC than 0x1007 (0: no window) and holds the command before, silently. A cycle's
    // command goes out once the feedback is in, the safe stop's just before the next SYNC
    // (to act at it), a period after the last: any window would drop some, the safe
    // stop's first. So none.
    if let Some(window) = facts.value(index::SYNC_WINDOW, 0)
        && window != 0
    {
        if facts.writable(index::SYNC_WINDOW, 0) == Some(false) {
            p.warnings.push(format!(
                "0x1007 synchronous window {window} us is read-only: the drive discards a command that comes later after SYNC, as the safe stop's do (just before the next SYNC, {} us after the last)",
                input.period_us
            ));
        } else {
            w(
                &mut p,
                index::SYNC_WINDOW,
                0,
                Value::U32(0),
                &format!(
                    "no synchronous window (was {window} us): the safe stop's command comes just before the next SYNC"
                ),
            );
        }
    }

    // Heartbeats.
    if facts.has(index::PRODUCER_HEARTBEAT, 0) {
        w(
            &mut p,
            index::PRODUCER_HEARTBEAT,
            0,
            Value::U16(input.drive_heartbeat_ms),
            "the drive's heartbeat, watched by the daemon",
        );
    } else {
        p.drive_heartbeat = false;
        p.warnings.push(
            "no 0x1017 producer heartbeat: the daemon watches the drive by its TPDOs only".into(),
        );
    }
    if let Some(sub) = consumer_entry(input, facts, &mut p) {
        let entry = ConsumerEntry {
            node: input.master,
            timeout: std::time::Duration::from_millis(u64::from(input.master_heartbeat_ms) * 3),
        };
        w(
            &mut p,
            index::CONSUMER_HEARTBEAT,
            sub,
            Value::U32(entry.to_u32()),
            "the drive watches the daemon's heartbeat",
        );
    } else {
        p.warnings.push(
            "no 0x1016 consumer heartbeat: the drive cannot watch the master (only its SYNC-loss reaction stops it if the daemon dies)"
                .into(),
        );
    }

    // The mode, last before the enable sequence; halt cleared first where a master left it
    // set, for drives refuse or ignore a change of mode under halt (REAL-DRIVES.md).
    if facts.has(index::MODES, 0) {
        if let Some(word) = facts
            .value(index::CONTROLWORD, 0)
            .filter(|w| *w as u16 & cia402::cw::HALT != 0)
        {
            w(
                &mut p,
                index::CONTROLWORD,
                0,
                Value::U16(0),
                &format!(
                    "halt cleared (controlword 0x{word:04X} has bit 8 set): drives refuse or ignore a change of mode while it is"
                ),
            );
            p.warnings.push(format!(
                "controlword 0x{word:04X}: halt (bit 8) left set, by another master or an earlier session; cleared (0x6040 = 0) before the mode is set"
            ));
        }
        w(
            &mut p,
            index::MODES,
            0,
            Value::I8(Mode::CyclicSyncTorque.code()),
            "cyclic synchronous torque",
        );
    } else {
        p.missing
            .push("no 0x6060 modes of operation: the mode cannot be selected".into());
    }
    p
}

/// The 0x1016 entry the daemon's watch goes into, if the drive has one: the entry that
/// watches the master's node already, else the first unused one, else sub 1, whose
/// watch it replaces (a warning). Another master the drive goes on watching is a warning
/// too: the drive reacts to its loss as well.
fn consumer_entry(input: &PlanInput<'_>, facts: &DriveFacts, p: &mut Plan) -> Option<u8> {
    let count = facts
        .value(index::CONSUMER_HEARTBEAT, 0)
        .map_or(1, |n| n.clamp(1, 127) as u8);
    let entries: Vec<(u8, Option<ConsumerEntry>)> = (1..=count)
        .filter(|&sub| facts.has(index::CONSUMER_HEARTBEAT, sub))
        .map(|sub| {
            let e = facts
                .value(index::CONSUMER_HEARTBEAT, sub)
                .and_then(|v| ConsumerEntry::from_u32(v as u32));
            (sub, e)
        })
        .collect();
    let ours = |e: &Option<ConsumerEntry>| e.is_some_and(|e| e.node == input.master);
    let sub = entries
        .iter()
        .find(|(_, e)| ours(e))
        .or_else(|| entries.iter().find(|(_, e)| e.is_none()))
        .or(entries.first())?
        .0;
    for (s, e) in &entries {
        let Some(e) = e.filter(|e| e.node != input.master) else {
            continue;
        };
        p.warnings.push(if *s == sub {
            format!(
                "0x1016 has no free entry: sub {s}'s watch of node {}'s heartbeat is replaced by the daemon's",
                e.node
            )
        } else {
            format!(
                "the drive also watches node {}'s heartbeat (0x1016:{s:02X}, {} ms): it reacts to that master's loss too",
                e.node,
                e.timeout.as_millis()
            )
        });
    }
    Some(sub)
}

fn velocity(input: &PlanInput<'_>, facts: &DriveFacts, p: &mut Plan) {
    let d = input.drive;
    let has = facts.has(index::SI_UNIT_VELOCITY, 0);
    let drive_unit = facts
        .value(index::SI_UNIT_VELOCITY, 0)
        .map(|v| SiVelocityUnit::from_u32(v as u32));
    match d.velocity_unit {
        VelocityUnit::Factor | VelocityUnit::CountsPerS => {
            p.scaling.velocity_units_per_rad_s = d.velocity_scale();
            p.scaling.velocity_unit = format!(
                "{} units per rad/s (drive.velocity_unit)",
                d.velocity_scale()
            );
            if let Some(u) = drive_unit {
                p.warnings.push(format!(
                    "0x60A9 SI unit velocity = {u}: not checked, the config gives the factor (set drive.velocity_unit = \"rpm\" to use it)"
                ));
            }
        }
        VelocityUnit::Rpm | VelocityUnit::RadPerS if has => {
            let writable = facts.writable(index::SI_UNIT_VELOCITY, 0) != Some(false);
            let prefix = d
                .velocity_prefix
                .or(if writable {
                    Some(-3)
                } else {
                    drive_unit.map(|u| u.prefix)
                })
                .unwrap_or(0);
            let want = d.si_velocity_unit(prefix);
            match (want, drive_unit) {
                (Some(want), Some(have)) if want == have => {}
                (Some(want), have) if writable => {
                    p.writes.push(PlannedWrite {
                        index: index::SI_UNIT_VELOCITY,
                        sub: 0,
                        value: Value::U32(want.to_u32()),
                        why: match have {
                            Some(h) => format!("velocity unit {want} instead of the drive's {h}"),
                            None => format!("velocity unit {want}"),
                        },
                    });
                }
                (Some(want), Some(have)) => p.missing.push(format!(
                    "0x60A9 SI unit velocity = {have} is read-only and not drive.velocity_unit/velocity_prefix ({want}): set them to the drive's"
                )),
                _ => {}
            }
            p.scaling.velocity_units_per_rad_s = d.velocity_scale_with(prefix);
            p.scaling.velocity_unit = want.map_or_else(String::new, |u| u.to_string());
        }
        VelocityUnit::Rpm | VelocityUnit::RadPerS => {
            p.scaling.velocity_units_per_rad_s = d.velocity_scale();
            let u = d.si_velocity_unit(d.velocity_prefix.unwrap_or(0));
            p.scaling.velocity_unit = u.map_or_else(String::new, |u| u.to_string());
            p.fallbacks.push(format!(
                "no 0x60A9 SI unit velocity: 0x606C taken to be in {} (drive.velocity_unit), unchecked",
                p.scaling.velocity_unit
            ));
        }
    }
    if p.scaling.velocity_from_position {
        p.fallbacks.push(
            "drive.velocity_feedback = \"position\": the controller's velocity is the position difference over the cycle period"
                .into(),
        );
    } else if p.scaling.velocity_units_per_rad_s < 100.0 {
        p.warnings.push(format!(
            "velocity resolution {:.4} rad/s (one 0x606C unit) is coarse beside the paper's Stribeck velocity of 0.1 rad/s: consider drive.velocity_feedback = \"position\"",
            1.0 / p.scaling.velocity_units_per_rad_s
        ));
    }
}

#[cfg(test)]
mod tests;
