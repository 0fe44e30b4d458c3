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
        c => match ErrorFamily::of(c) {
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
        },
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
        assert_eq!(describe(0x3210), "voltage");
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
        }
    }
}
