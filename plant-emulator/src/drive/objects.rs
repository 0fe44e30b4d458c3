//! The emulated drive's object dictionary: the CiA 301 communication objects and the
//! CiA 402 objects a CST drive has, with the default PDO mapping (ARCHITECTURE.md, Principles).

use can_protocol::cia402::{self, Mode};
use can_protocol::cob::{self, NodeId};
use can_protocol::od::{Entry, ObjectDictionary, Value};
use can_protocol::pdo::{self, CommParams, PdoCobId, PdoKind, PdoMapping};

use can_protocol::eds::DeviceInfo;

use crate::drive_config::DriveConfig;
use crate::emulator_config::{EmulatorConfig, ObjectValue, parse_object_key};

pub use can_protocol::profile::index;

/// The modes this drive implements.
pub const MODES: [Mode; 1] = [Mode::CyclicSyncTorque];

/// Default RPDO1: controlword + target torque (the profile's).
pub use can_protocol::profile::rpdo1 as default_rpdo1;
/// Default TPDO1: statusword + position actual + torque actual.
pub use can_protocol::profile::tpdo1 as default_tpdo1;
/// Default TPDO2: velocity actual.
pub use can_protocol::profile::tpdo2 as default_tpdo2;

/// The dictionary of a freshly reset drive.
pub fn dictionary(node: NodeId, drive: &DriveConfig, period_us: u32) -> ObjectDictionary {
    let mut od = ObjectDictionary::new();
    communication(&mut od, period_us);
    identity(&mut od, node);
    pdos(&mut od, node);
    for (i, name) in [
        (index::CONSUMER_HEARTBEAT, "consumer heartbeat time"),
        (index::IDENTITY, "identity object"),
    ] {
        od.set_object_name(i, name);
    }
    profile(&mut od, drive);
    od
}

/// CiA 301's communication objects: device type, error register, SYNC and its period, the
/// synchronous window, the maker's names, the heartbeats.
fn communication(od: &mut ObjectDictionary, period_us: u32) {
    let s = |t: &str| Value::VisibleString(t.to_owned());
    od.insert(
        0x1000,
        0,
        Entry::constant("device type", Value::U32(cia402::DEVICE_TYPE_SERVO)),
    );
    od.insert(
        index::ERROR_REGISTER,
        0,
        Entry::ro("error register", Value::U8(0)),
    );
    od.insert(
        index::COB_ID_SYNC,
        0,
        Entry::rw("COB-ID SYNC", Value::U32(u32::from(cob::SYNC))),
    );
    od.insert(
        index::CYCLE_PERIOD,
        0,
        Entry::rw("communication cycle period", Value::U32(period_us)),
    );
    od.insert(
        0x1007,
        0,
        Entry::rw("synchronous window length", Value::U32(0)),
    );
    od.insert(
        0x1008,
        0,
        Entry::constant(
            "manufacturer device name",
            s("hil-can emulated CiA 402 drive"),
        ),
    );
    od.insert(
        0x1009,
        0,
        Entry::constant("manufacturer hardware version", s("emulated (no hardware)")),
    );
    od.insert(
        0x100A,
        0,
        Entry::constant(
            "manufacturer software version",
            s(concat!("plant-emulator ", env!("CARGO_PKG_VERSION"))),
        ),
    );
    od.insert(
        index::CONSUMER_HEARTBEAT,
        0,
        Entry::constant("highest sub-index supported", Value::U8(1)),
    );
    od.insert(
        index::CONSUMER_HEARTBEAT,
        1,
        Entry::rw("consumer heartbeat time", Value::U32(0)),
    );
    od.insert(
        index::PRODUCER_HEARTBEAT,
        0,
        Entry::rw("producer heartbeat time", Value::U16(0)),
    );
}

/// 0x1018: the identity (the serial number is the node-ID).
fn identity(od: &mut ObjectDictionary, node: NodeId) {
    od.insert(
        0x1018,
        0,
        Entry::constant("highest sub-index supported", Value::U8(4)),
    );
    od.insert(0x1018, 1, Entry::ro("vendor-ID", Value::U32(0x0000_0000)));
    od.insert(
        0x1018,
        2,
        Entry::ro("product code", Value::U32(0x0000_0402)),
    );
    od.insert(
        0x1018,
        3,
        Entry::ro("revision number", Value::U32(0x0001_0000)),
    );
    od.insert(
        0x1018,
        4,
        Entry::ro("serial number", Value::U32(u32::from(node.get()))),
    );
}

/// Four RPDOs and four TPDOs: RPDO1, TPDO1 and TPDO2 mapped and valid (the profile's
/// defaults, synchronous), the others empty and invalid.
fn pdos(od: &mut ObjectDictionary, node: NodeId) {
    for n in 1..=4u8 {
        let (rmap, tmap) = match n {
            1 => (default_rpdo1(), default_tpdo1()),
            2 => (PdoMapping::default(), default_tpdo2()),
            _ => (PdoMapping::default(), PdoMapping::default()),
        };
        let valid_r = n == 1;
        let valid_t = n <= 2;
        let comm = |id: u16, valid: bool| CommParams {
            cob_id: PdoCobId {
                valid,
                ..PdoCobId::valid(id)
            },
            ..CommParams::synchronous(id)
        };
        pdo::insert_objects(
            od,
            PdoKind::Receive,
            n.into(),
            &comm(cob::rpdo(n, node), valid_r),
            &rmap,
        );
        pdo::insert_objects(
            od,
            PdoKind::Transmit,
            n.into(),
            &comm(cob::tpdo(n, node), valid_t),
            &tmap,
        );
    }
}

/// CiA 402's objects of a CST drive: the connection-loss and quick-stop reactions, the
/// power state machine's words, the modes, the actual values, the torques.
fn profile(od: &mut ObjectDictionary, drive: &DriveConfig) {
    // 0x6007: 1 = fault on connection loss (heartbeat or SYNC), 2 = disable voltage,
    // 3 = quick stop, 0 = no action.
    od.insert(
        index::ABORT_CONNECTION,
        0,
        Entry::rw("abort connection option code", Value::I16(1)).range(0, 3),
    );
    od.insert(index::ERROR_CODE, 0, Entry::ro("error code", Value::U16(0)));
    od.insert(
        index::CONTROLWORD,
        0,
        Entry::rw("controlword", Value::U16(0)).mappable(),
    );
    od.insert(
        index::STATUSWORD,
        0,
        Entry::ro("statusword", Value::U16(0)).mappable(),
    );
    od.insert(
        index::QUICK_STOP_OPTION,
        0,
        Entry::rw("quick stop option code", Value::I16(2)).range(0, 8),
    );
    od.insert(
        index::MODES,
        0,
        Entry::rw("modes of operation", Value::I8(0)).mappable(),
    );
    od.insert(
        index::MODES_DISPLAY,
        0,
        Entry::ro("modes of operation display", Value::I8(0)).mappable(),
    );
    od.insert(
        index::POSITION_ACTUAL,
        0,
        Entry::ro("position actual value", Value::I32(0)).mappable(),
    );
    od.insert(
        index::VELOCITY_ACTUAL,
        0,
        Entry::ro("velocity actual value", Value::I32(0)).mappable(),
    );
    od.insert(
        index::TARGET_TORQUE,
        0,
        Entry::rw("target torque", Value::I16(0)).mappable(),
    );
    od.insert(
        index::MAX_TORQUE,
        0,
        Entry::rw("max torque", Value::U16(drive.max_torque_permille)).mappable(),
    );
    od.insert(
        index::RATED_TORQUE,
        0,
        Entry::rw("motor rated torque", Value::U32(drive.rated_torque_mnm))
            .range(1, i64::from(u32::MAX)),
    );
    od.insert(
        index::TORQUE_ACTUAL,
        0,
        Entry::ro("torque actual value", Value::I16(0)).mappable(),
    );
    od.insert(
        index::SUPPORTED_MODES,
        0,
        Entry::ro(
            "supported drive modes",
            Value::U32(cia402::supported_modes(&MODES)),
        ),
    );
}

/// What [`build`] could not fill: objects the EDS lists without a value (they hold zero),
/// and `[emulator.values]` keys the dictionary has no entry for, or values of the wrong
/// type.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct BuildReport {
    /// `(index, sub)` the EDS gives no value for and the config does not set.
    pub without_value: Vec<(u16, u8)>,
    /// Problems with `[emulator.values]`, each naming the key.
    pub bad_values: Vec<String>,
}

/// The dictionary of a freshly reset drive of this config: the EDS's (`emulator.eds`) or
/// the built-in one, then `[emulator.values]` over it.
pub fn build(
    node: NodeId,
    drive: &DriveConfig,
    period_us: u32,
    emu: &EmulatorConfig,
) -> (ObjectDictionary, BuildReport) {
    let mut report = BuildReport::default();
    let mut od = match &emu.eds_loaded {
        Some(eds) => {
            let (mut od, without) = eds.to_dictionary(node);
            report.without_value = without;
            // What the EDS does not say but every drive does: PDO parameters change in
            // pre-operational only (CiA 301 allows either; most CiA 402 drives do this).
            let pdo_params: Vec<(u16, u8)> = od
                .iter()
                .filter(|((i, s), e)| {
                    (0x1400..=0x1BFF).contains(i) && *s > 0 && e.access.writable()
                })
                .map(|(k, _)| k)
                .collect();
            for (i, s) in pdo_params {
                if let Some(mut e) = od.entry(i, s).cloned() {
                    e.pre_operational_only = true;
                    od.insert(i, s, e);
                }
            }
            od
        }
        None => dictionary(node, drive, period_us),
    };
    for (key, v) in &emu.values {
        let Some((i, s)) = parse_object_key(key) else {
            report
                .bad_values
                .push(format!("emulator.values.\"{key}\": not an object key"));
            continue;
        };
        let Some(ty) = od.entry(i, s).map(|e| e.data_type()) else {
            report.bad_values.push(format!(
                "emulator.values.\"{key}\": the drive has no object 0x{i:04X}:{s:02X}"
            ));
            continue;
        };
        let value = match v {
            ObjectValue::Integer(n) => Value::range_of(ty)
                .filter(|(lo, hi)| (*lo..=*hi).contains(&i128::from(*n)))
                .and_then(|_| Value::from_i64(ty, *n)),
            ObjectValue::Text(t) if ty == can_protocol::od::DataType::VisibleString => {
                Some(Value::VisibleString(t.clone()))
            }
            ObjectValue::Text(_) => None,
        };
        match value {
            Some(v) => {
                od.set(i, s, v);
                report.without_value.retain(|k| *k != (i, s));
            }
            None => report
                .bad_values
                .push(format!("emulator.values.\"{key}\" = {v:?}: not a {ty:?}")),
        }
    }
    // A drive checks PDO parameter writes as CiA 301 devices do.
    od.add_write_check(can_protocol::pdo::check_parameter_write);
    (od, report)
}

/// The device information of the built-in drive, for its EDS.
pub fn builtin_device_info() -> DeviceInfo {
    DeviceInfo {
        vendor_name: "hil-can".into(),
        vendor_number: Some(0),
        product_name: "hil-can emulated CiA 402 drive".into(),
        product_number: Some(0x0402),
        revision_number: Some(0x0001_0000),
        order_code: String::new(),
        baud_rates_kbit: vec![10, 20, 50, 125, 250, 500, 800, 1000],
        simple_boot_up_master: false,
        simple_boot_up_slave: true,
        granularity: 8,
        nr_of_rx_pdo: 4,
        nr_of_tx_pdo: 4,
        lss_supported: false,
    }
}
