//! Emergency messages (CiA 301 v4.2, 7.2.7) and the error codes a drive reports.

use crate::cob::{self, NodeId};
use crate::decode::{DecodeError, expect};
use crate::frame::CanFrame;

/// Emergency error codes used in this project (CiA 301 Table 21; CiA 402 Annex for 0x8700).
pub mod code {
    /// Error reset or no error.
    pub const NO_ERROR: u16 = 0x0000;
    /// Generic error.
    pub const GENERIC: u16 = 0x1000;
    /// Internal software error.
    pub const SOFTWARE_INTERNAL: u16 = 0x6100;
    /// Communication (generic).
    pub const COMMUNICATION: u16 = 0x8100;
    /// CAN overrun (objects lost).
    pub const CAN_OVERRUN: u16 = 0x8110;
    /// CAN in error passive mode.
    pub const CAN_ERROR_PASSIVE: u16 = 0x8120;
    /// Life guard error or heartbeat error.
    pub const HEARTBEAT: u16 = 0x8130;
    /// Recovered from bus off.
    pub const BUS_OFF_RECOVERED: u16 = 0x8140;
    /// PDO not processed due to length error.
    pub const PDO_LENGTH: u16 = 0x8210;
    /// PDO length exceeded.
    pub const PDO_LENGTH_EXCEEDED: u16 = 0x8220;
    /// Unexpected SYNC data length.
    pub const SYNC_LENGTH: u16 = 0x8240;
    /// RPDO timeout.
    pub const RPDO_TIMEOUT: u16 = 0x8250;
    /// Sync controller error (CiA 402): SYNC lost while synchronous operation was enabled.
    pub const SYNC_CONTROLLER: u16 = 0x8700;
    /// Following error (CiA 402).
    pub const FOLLOWING_ERROR: u16 = 0x8611;
}

/// The family of an error code, from its high byte (CiA 301 Table 21).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ErrorFamily {
    /// 00xx: error reset or no error.
    NoError,
    /// 10xx: generic error.
    Generic,
    /// 2xxx: current.
    Current,
    /// 3xxx: voltage.
    Voltage,
    /// 4xxx: temperature.
    Temperature,
    /// 50xx: device hardware.
    DeviceHardware,
    /// 6xxx: device software.
    DeviceSoftware,
    /// 7xxx: additional modules.
    AdditionalModules,
    /// 8xxx: monitoring (communication, protocol, ...).
    Monitoring,
    /// 90xx: external error.
    External,
    /// F0xx: additional functions.
    AdditionalFunctions,
    /// FFxx: device specific.
    DeviceSpecific,
    /// A code outside the families CiA 301 defines.
    Unknown,
}

impl ErrorFamily {
    /// Classifies a code.
    pub fn of(code: u16) -> Self {
        match code >> 8 {
            0x00 => Self::NoError,
            0x10 => Self::Generic,
            0x20..=0x2F => Self::Current,
            0x30..=0x3F => Self::Voltage,
            0x40..=0x4F => Self::Temperature,
            0x50 => Self::DeviceHardware,
            0x60..=0x6F => Self::DeviceSoftware,
            0x70..=0x7F => Self::AdditionalModules,
            0x80..=0x8F => Self::Monitoring,
            0x90 => Self::External,
            0xF0 => Self::AdditionalFunctions,
            0xFF => Self::DeviceSpecific,
            _ => Self::Unknown,
        }
    }
}

/// A short English description of a code, for logs and error reports.
pub fn describe(code: u16) -> &'static str {
    match code {
        code::NO_ERROR => "error reset or no error",
        code::SOFTWARE_INTERNAL => "internal software error",
        code::COMMUNICATION => "communication error",
        code::CAN_OVERRUN => "CAN overrun (objects lost)",
        code::CAN_ERROR_PASSIVE => "CAN in error passive mode",
        code::HEARTBEAT => "life guard or heartbeat error",
        code::BUS_OFF_RECOVERED => "recovered from bus off",
        code::PDO_LENGTH => "PDO not processed due to length error",
        code::PDO_LENGTH_EXCEEDED => "PDO length exceeded",
        code::SYNC_LENGTH => "unexpected SYNC data length",
        code::RPDO_TIMEOUT => "RPDO timeout",
        code::SYNC_CONTROLLER => "sync controller error (SYNC lost)",
        code::FOLLOWING_ERROR => "following error",
        // The common specific codes of CiA 402 (Annex: error codes) and CiA 301.
        0x2310 => "continuous overcurrent",
        0x2320 => "short circuit or earth leakage",
        0x2330 => "earth leakage",
        0x2340 => "short circuit",
        0x3110 => "mains overvoltage",
        0x3120 => "mains undervoltage",
        0x3130 => "phase failure",
        0x3210 => "DC link overvoltage",
        0x3220 => "DC link undervoltage",
        0x3230 => "load error (DC link)",
        0x4110 => "excess ambient temperature",
        0x4210 => "excess temperature device",
        0x4310 => "excess temperature drive (power stage)",
        0x4410 => "excess temperature supply",
        0x5112 => "supply voltage low (+24 V)",
        0x5530 => "data storage (non-volatile memory)",
        0x7121 => "motor blocked",
        0x7300 => "sensor (encoder) error",
        0x7305 => "incremental sensor 1 fault (encoder)",
        0x7306 => "incremental sensor 2 fault (encoder)",
        0x7310 => "speed sensor (velocity feedback)",
        0x7320 => "position sensor",
        0x8111 => "CAN overrun (objects lost)",
        0x8200 => "protocol error",
        0x8400 => "velocity (speed controller) error",
        0x8500 => "position controller error",
        0x8612 => "reference limit",
        0x8A00 => "homing error",
        c if c >= 0xFF00 => "manufacturer-specific error",
        c => family_name(ErrorFamily::of(c)),
    }
}

/// Error register bits (object 0x1001, CiA 301 7.5.2.2).
pub mod register {
    /// Generic error (set whenever any error is present).
    pub const GENERIC: u8 = 0x01;
    /// Current.
    pub const CURRENT: u8 = 0x02;
    /// Voltage.
    pub const VOLTAGE: u8 = 0x04;
    /// Temperature.
    pub const TEMPERATURE: u8 = 0x08;
    /// Communication error (overrun, error state).
    pub const COMMUNICATION: u8 = 0x10;
    /// Device profile specific.
    pub const PROFILE: u8 = 0x20;
    /// Manufacturer specific.
    pub const MANUFACTURER: u8 = 0x80;
}

/// The names of the bits set in an error register (0x1001), e.g. "generic, current".
pub fn register_names(r: u8) -> String {
    const NAMES: [(u8, &str); 7] = [
        (register::GENERIC, "generic"),
        (register::CURRENT, "current"),
        (register::VOLTAGE, "voltage"),
        (register::TEMPERATURE, "temperature"),
        (register::COMMUNICATION, "communication"),
        (register::PROFILE, "device profile specific"),
        (register::MANUFACTURER, "manufacturer specific"),
    ];
    let mut out: Vec<&str> = NAMES
        .iter()
        .filter(|(bit, _)| r & bit != 0)
        .map(|(_, n)| *n)
        .collect();
    if r & 0x40 != 0 {
        out.push("reserved bit 6");
    }
    if out.is_empty() {
        "none".to_owned()
    } else {
        out.join(", ")
    }
}

/// One line for a log: the code with its meaning and family, the error register with its
/// bits named, and the manufacturer bytes; a manufacturer-specific code (0xFF00..) names the
/// drive's vendor id (0x1018:1), if known, as only its manual says what it means.
pub fn explain(e: &Emcy, vendor_id: Option<u32>) -> String {
    let m = e.manufacturer;
    let mut s = format!(
        "0x{:04X} {} ({}), error register 0x{:02X} [{}], manufacturer bytes {:02X} {:02X} {:02X} {:02X} {:02X}",
        e.error_code,
        describe(e.error_code),
        family_name(e.family()),
        e.error_register,
        register_names(e.error_register),
        m[0],
        m[1],
        m[2],
        m[3],
        m[4],
    );
    if e.error_code >= 0xFF00 || e.family() == ErrorFamily::DeviceSpecific {
        match vendor_id {
            Some(v) => s.push_str(&format!(" (vendor 0x{v:08X}: see its manual)")),
            None => s.push_str(" (vendor unknown: see the drive's manual)"),
        }
    }
    s
}

/// The family's name, the description of a code this crate knows no better.
fn family_name(f: ErrorFamily) -> &'static str {
    match f {
        ErrorFamily::NoError => "error reset or no error",
        ErrorFamily::Generic => "generic error",
        ErrorFamily::Current => "current",
        ErrorFamily::Voltage => "voltage",
        ErrorFamily::Temperature => "temperature",
        ErrorFamily::DeviceHardware => "device hardware",
        ErrorFamily::DeviceSoftware => "device software",
        ErrorFamily::AdditionalModules => "additional modules",
        ErrorFamily::Monitoring => "monitoring",
        ErrorFamily::External => "external error",
        ErrorFamily::AdditionalFunctions => "additional functions",
        ErrorFamily::DeviceSpecific => "device specific",
        ErrorFamily::Unknown => "unknown error code",
    }
}

/// One EMCY message: always 8 bytes on `0x080+n`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Emcy {
    /// The producing node.
    pub node: NodeId,
    /// Emergency error code (bytes 0-1, little endian).
    pub error_code: u16,
    /// Error register, object 0x1001 (byte 2).
    pub error_register: u8,
    /// Manufacturer-specific error field (bytes 3-7).
    pub manufacturer: [u8; 5],
}

impl Emcy {
    /// Encodes on the node's default EMCY COB-ID.
    pub fn encode(&self) -> CanFrame {
        let [lo, hi] = self.error_code.to_le_bytes();
        let m = self.manufacturer;
        CanFrame::standard(
            cob::emcy(self.node),
            &[lo, hi, self.error_register, m[0], m[1], m[2], m[3], m[4]],
        )
    }

    /// Decodes any node's EMCY.
    pub fn decode(frame: &CanFrame) -> Result<Self, DecodeError> {
        const WHAT: &str = "EMCY";
        let raw = frame.standard_id().unwrap_or(0);
        let node = match cob::classify(raw) {
            Some(cob::Function::Emcy(n)) => n,
            _ => {
                return Err(DecodeError::WrongId {
                    what: WHAT,
                    expected: cob::EMCY_BASE,
                    got: frame.id(),
                });
            }
        };
        let d = expect(frame, WHAT, raw, &[8], "8")?;
        Ok(Self {
            node,
            error_code: u16::from_le_bytes([d[0], d[1]]),
            error_register: d[2],
            manufacturer: [d[3], d[4], d[5], d[6], d[7]],
        })
    }

    /// The code's family.
    pub fn family(&self) -> ErrorFamily {
        ErrorFamily::of(self.error_code)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::text::parse_frame;
    use proptest::prelude::*;

    #[test]
    fn emcy_bytes() {
        // Heartbeat consumer error 0x8130 with the communication bit in 0x1001, node 2.
        let f = parse_frame("082#3081110000000000").unwrap();
        let e = Emcy::decode(&f).unwrap();
        assert_eq!(e.node.get(), 2);
        assert_eq!(e.error_code, code::HEARTBEAT);
        assert_eq!(
            e.error_register,
            register::GENERIC | register::COMMUNICATION
        );
        assert_eq!(e.family(), ErrorFamily::Monitoring);
        assert_eq!(e.encode(), f);
        assert!(matches!(
            Emcy::decode(&parse_frame("082#3081").unwrap()),
            Err(DecodeError::WrongLength { got: 2, .. })
        ));
        // 0x080 itself is SYNC, not an EMCY.
        assert!(matches!(
            Emcy::decode(&parse_frame("080#0000000000000000").unwrap()),
            Err(DecodeError::WrongId { .. })
        ));
    }

    #[test]
    fn families_and_descriptions() {
        assert_eq!(ErrorFamily::of(0x2310), ErrorFamily::Current);
        assert_eq!(ErrorFamily::of(0x4210), ErrorFamily::Temperature);
        assert_eq!(ErrorFamily::of(0xFF01), ErrorFamily::DeviceSpecific);
        assert_eq!(ErrorFamily::of(0xA000), ErrorFamily::Unknown);
        assert_eq!(describe(0x8210), "PDO not processed due to length error");
        assert_eq!(describe(0x3210), "DC link overvoltage");
        assert_eq!(describe(0x3299), "voltage");
    }

    #[test]
    fn explained_for_a_log() {
        // Overcurrent from an EPOS4-like drive, register generic + current.
        let e = Emcy::decode(&parse_frame("081#10230301020304AA").unwrap()).unwrap();
        assert_eq!(
            explain(&e, Some(0xFB)),
            "0x2310 continuous overcurrent (current), error register 0x03 [generic, current], manufacturer bytes 01 02 03 04 AA"
        );
        let m = Emcy::decode(&parse_frame("081#01FF810000000000").unwrap()).unwrap();
        let text = explain(&m, Some(0xFB));
        assert!(
            text.starts_with("0xFF01 manufacturer-specific error (device specific)"),
            "{text}"
        );
        assert!(
            text.contains("[generic, manufacturer specific]")
                && text.ends_with("(vendor 0x000000FB: see its manual)"),
            "{text}"
        );
        assert!(explain(&m, None).ends_with("(vendor unknown: see the drive's manual)"));
        assert_eq!(register_names(0), "none");
        assert_eq!(
            register_names(0x7F),
            "generic, current, voltage, temperature, communication, device profile specific, reserved bit 6"
        );
        for (code, meaning) in [
            (0x3220, "DC link undervoltage"),
            (0x4310, "excess temperature drive (power stage)"),
            (0x7305, "incremental sensor 1 fault (encoder)"),
            (0x8700, "sync controller error (SYNC lost)"),
            (0x8130, "life guard or heartbeat error"),
            (0x8210, "PDO not processed due to length error"),
        ] {
            assert_eq!(describe(code), meaning);
        }
    }

    proptest! {
        #[test]
        fn emcy_round_trip(n in 1u8..=127, c in any::<u16>(), r in any::<u8>(), m in any::<[u8; 5]>()) {
            let e = Emcy { node: NodeId::new(n).unwrap(), error_code: c, error_register: r, manufacturer: m };
            prop_assert_eq!(Emcy::decode(&e.encode()), Ok(e));
        }

        #[test]
        fn arbitrary_frames_never_panic(f in crate::arbitrary::frame()) {
            let _ = Emcy::decode(&f);
            let _ = describe(u16::from_le_bytes([f.dlc(), f.data().first().copied().unwrap_or(0)]));
            if let Ok(e) = Emcy::decode(&f) {
                let _ = explain(&e, Some(1));
            }
        }
    }
}
