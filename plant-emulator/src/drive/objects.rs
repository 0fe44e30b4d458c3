//! The emulated drive's object dictionary: the CiA 301 communication objects and the
//! CiA 402 objects a CST drive has, with the default PDO mapping of DESIGN.md.

use can_protocol::cia402::{self, Mode};
use can_protocol::cob::{self, NodeId};
use can_protocol::od::{Entry, ObjectDictionary, Value};
use can_protocol::pdo::{self, CommParams, MapEntry, PdoCobId, PdoKind, PdoMapping};

use crate::drive_config::DriveConfig;

/// Object indices used by the drive logic.
pub mod index {
    /// Error register.
    pub const ERROR_REGISTER: u16 = 0x1001;
    /// COB-ID SYNC.
    pub const COB_ID_SYNC: u16 = 0x1005;
    /// Communication cycle period [us].
    pub const CYCLE_PERIOD: u16 = 0x1006;
    /// Consumer heartbeat time.
    pub const CONSUMER_HEARTBEAT: u16 = 0x1016;
    /// Producer heartbeat time [ms].
    pub const PRODUCER_HEARTBEAT: u16 = 0x1017;
    /// Abort connection option code.
    pub const ABORT_CONNECTION: u16 = 0x6007;
    /// Error code.
    pub const ERROR_CODE: u16 = 0x603F;
    /// Controlword.
    pub const CONTROLWORD: u16 = 0x6040;
    /// Statusword.
    pub const STATUSWORD: u16 = 0x6041;
    /// Quick stop option code.
    pub const QUICK_STOP_OPTION: u16 = 0x605A;
    /// Modes of operation.
    pub const MODES: u16 = 0x6060;
    /// Modes of operation display.
    pub const MODES_DISPLAY: u16 = 0x6061;
    /// Position actual value [counts].
    pub const POSITION_ACTUAL: u16 = 0x6064;
    /// Velocity actual value [velocity units].
    pub const VELOCITY_ACTUAL: u16 = 0x606C;
    /// Target torque [per mille of rated].
    pub const TARGET_TORQUE: u16 = 0x6071;
    /// Max torque [per mille of rated].
    pub const MAX_TORQUE: u16 = 0x6072;
    /// Motor rated torque [mNm].
    pub const RATED_TORQUE: u16 = 0x6076;
    /// Torque actual value [per mille of rated].
    pub const TORQUE_ACTUAL: u16 = 0x6077;
    /// Supported drive modes.
    pub const SUPPORTED_MODES: u16 = 0x6502;
}

/// The modes this drive implements.
pub const MODES: [Mode; 1] = [Mode::CyclicSyncTorque];

/// Default RPDO1: controlword + target torque.
pub fn default_rpdo1() -> PdoMapping {
    PdoMapping::new(&[
        MapEntry::new(index::CONTROLWORD, 0, 16),
        MapEntry::new(index::TARGET_TORQUE, 0, 16),
    ])
    .unwrap_or_default()
}

/// Default TPDO1: statusword + position actual + torque actual.
pub fn default_tpdo1() -> PdoMapping {
    PdoMapping::new(&[
        MapEntry::new(index::STATUSWORD, 0, 16),
        MapEntry::new(index::POSITION_ACTUAL, 0, 32),
        MapEntry::new(index::TORQUE_ACTUAL, 0, 16),
    ])
    .unwrap_or_default()
}

/// Default TPDO2: velocity actual.
pub fn default_tpdo2() -> PdoMapping {
    PdoMapping::new(&[MapEntry::new(index::VELOCITY_ACTUAL, 0, 32)]).unwrap_or_default()
}

/// The dictionary of a freshly reset drive.
pub fn dictionary(node: NodeId, drive: &DriveConfig, period_us: u32) -> ObjectDictionary {
    let mut od = ObjectDictionary::new();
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
            &mut od,
            PdoKind::Receive,
            n.into(),
            &comm(cob::rpdo(n, node), valid_r),
            &rmap,
        );
        pdo::insert_objects(
            &mut od,
            PdoKind::Transmit,
            n.into(),
            &comm(cob::tpdo(n, node), valid_t),
            &tmap,
        );
    }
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
    od
}
