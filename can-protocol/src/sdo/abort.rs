//! SDO abort codes (CiA 301 v4.2, 7.2.4.3.17, Table 22): the full set.

use std::fmt;

macro_rules! abort_codes {
    ($($(#[$doc:meta])* $name:ident = $value:literal, $text:literal;)*) => {
        /// An SDO abort code. [`SdoAbortCode::Other`] keeps codes outside Table 22 intact.
        #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
        pub enum SdoAbortCode {
            $($(#[$doc])* $name,)*
            /// A code that CiA 301 does not define (manufacturer specific); kept as received.
            Other(u32),
        }

        impl SdoAbortCode {
            /// Every code of Table 22, in table order.
            pub const ALL: &'static [SdoAbortCode] = &[$(SdoAbortCode::$name,)*];

            /// The 32-bit code as on the wire.
            pub fn code(self) -> u32 {
                match self {
                    $(Self::$name => $value,)*
                    Self::Other(c) => c,
                }
            }

            /// The code for a 32-bit value; unknown values become [`SdoAbortCode::Other`].
            pub fn from_code(code: u32) -> Self {
                match code {
                    $($value => Self::$name,)*
                    c => Self::Other(c),
                }
            }

            /// The meaning, as CiA 301 words it.
            pub fn description(self) -> &'static str {
                match self {
                    $(Self::$name => $text,)*
                    Self::Other(_) => "abort code not defined by CiA 301",
                }
            }
        }
    };
}

abort_codes! {
    /// Toggle bit not alternated.
    ToggleBit = 0x0503_0000, "toggle bit not alternated";
    /// SDO protocol timed out.
    Timeout = 0x0504_0000, "SDO protocol timed out";
    /// Client/server command specifier not valid or unknown.
    InvalidCommand = 0x0504_0001, "client/server command specifier not valid or unknown";
    /// Invalid block size (block mode only).
    InvalidBlockSize = 0x0504_0002, "invalid block size";
    /// Invalid sequence number (block mode only).
    InvalidSequence = 0x0504_0003, "invalid sequence number";
    /// CRC error (block mode only).
    Crc = 0x0504_0004, "CRC error";
    /// Out of memory.
    OutOfMemory = 0x0504_0005, "out of memory";
    /// Unsupported access to an object.
    UnsupportedAccess = 0x0601_0000, "unsupported access to an object";
    /// Attempt to read a write-only object.
    WriteOnly = 0x0601_0001, "attempt to read a write only object";
    /// Attempt to write a read-only object.
    ReadOnly = 0x0601_0002, "attempt to write a read only object";
    /// Object does not exist in the object dictionary.
    NoObject = 0x0602_0000, "object does not exist in the object dictionary";
    /// Object cannot be mapped to the PDO.
    NotMappable = 0x0604_0041, "object cannot be mapped to the PDO";
    /// The number and length of the objects to be mapped would exceed PDO length.
    PdoLength = 0x0604_0042, "the number and length of the objects to be mapped would exceed PDO length";
    /// General parameter incompatibility reason.
    ParameterIncompatible = 0x0604_0043, "general parameter incompatibility reason";
    /// General internal incompatibility in the device.
    InternalIncompatible = 0x0604_0047, "general internal incompatibility in the device";
    /// Access failed due to a hardware error.
    Hardware = 0x0606_0000, "access failed due to a hardware error";
    /// Data type does not match, length of service parameter does not match.
    LengthMismatch = 0x0607_0010, "data type does not match, length of service parameter does not match";
    /// Data type does not match, length of service parameter too high.
    LengthTooHigh = 0x0607_0012, "data type does not match, length of service parameter too high";
    /// Data type does not match, length of service parameter too low.
    LengthTooLow = 0x0607_0013, "data type does not match, length of service parameter too low";
    /// Sub-index does not exist.
    NoSubindex = 0x0609_0011, "sub-index does not exist";
    /// Invalid value for parameter (download only).
    InvalidValue = 0x0609_0030, "invalid value for parameter";
    /// Value of parameter written too high (download only).
    ValueTooHigh = 0x0609_0031, "value of parameter written too high";
    /// Value of parameter written too low (download only).
    ValueTooLow = 0x0609_0032, "value of parameter written too low";
    /// Maximum value is less than minimum value.
    MaxLessThanMin = 0x0609_0036, "maximum value is less than minimum value";
    /// Resource not available: SDO connection.
    NoResource = 0x060A_0023, "resource not available: SDO connection";
    /// General error.
    General = 0x0800_0000, "general error";
    /// Data cannot be transferred or stored to the application.
    CannotStore = 0x0800_0020, "data cannot be transferred or stored to the application";
    /// ... because of local control.
    LocalControl = 0x0800_0021, "data cannot be transferred or stored to the application because of local control";
    /// ... because of the present device state.
    DeviceState = 0x0800_0022, "data cannot be transferred or stored to the application because of the present device state";
    /// Object dictionary dynamic generation fails or no object dictionary is present.
    NoDictionary = 0x0800_0023, "object dictionary dynamic generation fails or no object dictionary is present";
    /// No data available.
    NoData = 0x0800_0024, "no data available";
}

impl fmt::Display for SdoAbortCode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "0x{:08X} ({})", self.code(), self.description())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn table_22_has_every_code_once() {
        assert_eq!(SdoAbortCode::ALL.len(), 31);
        let mut codes: Vec<u32> = SdoAbortCode::ALL.iter().map(|c| c.code()).collect();
        codes.sort_unstable();
        codes.dedup();
        assert_eq!(codes.len(), 31);
        assert_eq!(SdoAbortCode::from_code(0x0602_0000), SdoAbortCode::NoObject);
        assert_eq!(
            SdoAbortCode::DeviceState.to_string(),
            "0x08000022 (data cannot be transferred or stored to the application because of the present device state)"
        );
    }

    proptest! {
        #[test]
        fn code_round_trip(c in any::<u32>()) {
            prop_assert_eq!(SdoAbortCode::from_code(c).code(), c);
        }
    }
}
