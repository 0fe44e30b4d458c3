//! The cyclic synchronous torque profile both sides agree on: the CiA 402 objects a CST
//! master touches, the PDO set it maps (ARCHITECTURE.md, Principles: RPDO1 controlword + target torque;
//! TPDO1 statusword + position + torque; TPDO2 velocity), and the SI unit codes of
//! 0x60A9 (CiA 402-2, 0x60A8/0x60A9: prefix in bits 24-31, unit in 16-23, time in 8-15).

use crate::pdo::{MapEntry, PdoMapping};

/// Object indices of CiA 301 and CiA 402 that the daemon and the emulated drive use.
pub mod index {
    /// Device type.
    pub const DEVICE_TYPE: u16 = 0x1000;
    /// Error register.
    pub const ERROR_REGISTER: u16 = 0x1001;
    /// Pre-defined error field (error history).
    pub const ERROR_HISTORY: u16 = 0x1003;
    /// COB-ID SYNC.
    pub const COB_ID_SYNC: u16 = 0x1005;
    /// Communication cycle period \[us\].
    pub const CYCLE_PERIOD: u16 = 0x1006;
    /// Synchronous window length \[us\] (0: not used): synchronous RPDOs that come later
    /// after SYNC are discarded.
    pub const SYNC_WINDOW: u16 = 0x1007;
    /// Consumer heartbeat time.
    pub const CONSUMER_HEARTBEAT: u16 = 0x1016;
    /// Producer heartbeat time \[ms\].
    pub const PRODUCER_HEARTBEAT: u16 = 0x1017;
    /// Identity object.
    pub const IDENTITY: u16 = 0x1018;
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
    /// Position actual value \[counts\].
    pub const POSITION_ACTUAL: u16 = 0x6064;
    /// Velocity actual value [velocity units].
    pub const VELOCITY_ACTUAL: u16 = 0x606C;
    /// Target torque [per mille of rated].
    pub const TARGET_TORQUE: u16 = 0x6071;
    /// Max torque [per mille of rated].
    pub const MAX_TORQUE: u16 = 0x6072;
    /// Motor rated current \[mA\].
    pub const RATED_CURRENT: u16 = 0x6075;
    /// Motor rated torque \[mNm\] (some makers' another unit: `crate::makers`).
    pub const RATED_TORQUE: u16 = 0x6076;
    /// Torque actual value [per mille of rated].
    pub const TORQUE_ACTUAL: u16 = 0x6077;
    /// SI unit velocity.
    pub const SI_UNIT_VELOCITY: u16 = 0x60A9;
    /// Interpolation time period (sub 1 value, sub 2 power of ten of seconds).
    pub const INTERPOLATION_PERIOD: u16 = 0x60C2;
    /// Supported drive modes.
    pub const SUPPORTED_MODES: u16 = 0x6502;
}

/// RPDO1: controlword + target torque.
pub fn rpdo1() -> PdoMapping {
    PdoMapping::new(&[
        MapEntry::new(index::CONTROLWORD, 0, 16),
        MapEntry::new(index::TARGET_TORQUE, 0, 16),
    ])
    .unwrap_or_default()
}

/// TPDO1: statusword + position actual + torque actual.
pub fn tpdo1() -> PdoMapping {
    PdoMapping::new(&[
        MapEntry::new(index::STATUSWORD, 0, 16),
        MapEntry::new(index::POSITION_ACTUAL, 0, 32),
        MapEntry::new(index::TORQUE_ACTUAL, 0, 16),
    ])
    .unwrap_or_default()
}

/// TPDO2: velocity actual.
pub fn tpdo2() -> PdoMapping {
    PdoMapping::new(&[MapEntry::new(index::VELOCITY_ACTUAL, 0, 32)]).unwrap_or_default()
}

/// SI unit code of a revolution (CiA 402-2).
pub const UNIT_REVOLUTION: u8 = 0xB4;
/// SI unit code of a radian.
pub const UNIT_RADIAN: u8 = 0x10;
/// SI unit code of a second.
pub const UNIT_SECOND: u8 = 0x03;
/// SI unit code of a minute.
pub const UNIT_MINUTE: u8 = 0x47;

/// A velocity unit as 0x60A9 gives it: `10^prefix` `numerator` per `denominator`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SiVelocityUnit {
    /// Power of ten (bits 24-31, signed).
    pub prefix: i8,
    /// Position unit (bits 16-23): revolution 0xB4, radian 0x10.
    pub numerator: u8,
    /// Time unit (bits 8-15): second 0x03, minute 0x47.
    pub denominator: u8,
}

impl SiVelocityUnit {
    /// `10^prefix` rpm.
    pub fn rpm(prefix: i8) -> Self {
        Self {
            prefix,
            numerator: UNIT_REVOLUTION,
            denominator: UNIT_MINUTE,
        }
    }

    /// Decodes 0x60A9.
    pub fn from_u32(raw: u32) -> Self {
        Self {
            prefix: (raw >> 24) as u8 as i8,
            numerator: (raw >> 16) as u8,
            denominator: (raw >> 8) as u8,
        }
    }

    /// Encodes 0x60A9.
    pub fn to_u32(self) -> u32 {
        (u32::from(self.prefix as u8) << 24)
            | (u32::from(self.numerator) << 16)
            | (u32::from(self.denominator) << 8)
    }

    /// Units per rad/s of motor velocity; `None` for a unit this cannot convert (drive
    /// units, increments: the config must give the factor).
    pub fn units_per_rad_s(self) -> Option<f64> {
        let per_rad = match self.numerator {
            UNIT_REVOLUTION => 1.0 / std::f64::consts::TAU,
            UNIT_RADIAN => 1.0,
            _ => return None,
        };
        let per_s = match self.denominator {
            UNIT_SECOND => 1.0,
            UNIT_MINUTE => 60.0,
            _ => return None,
        };
        Some(per_rad * per_s * 10f64.powi(-i32::from(self.prefix)))
    }
}

impl std::fmt::Display for SiVelocityUnit {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let num = match self.numerator {
            UNIT_REVOLUTION => "rev".to_owned(),
            UNIT_RADIAN => "rad".to_owned(),
            n => format!("unit 0x{n:02X}"),
        };
        let den = match self.denominator {
            UNIT_SECOND => "s".to_owned(),
            UNIT_MINUTE => "min".to_owned(),
            n => format!("unit 0x{n:02X}"),
        };
        write!(f, "1e{} {num}/{den} (0x{:08X})", self.prefix, self.to_u32())
    }
}

/// The interpolation period 0x60C2 for a cycle period: (value, power of ten of seconds),
/// the coarsest exponent that represents it exactly in a UNSIGNED8 value.
pub fn interpolation_period(period_us: u32) -> Option<(u8, i8)> {
    let mut v = u64::from(period_us);
    let mut exp: i8 = -6;
    while v % 10 == 0 && v > 0 && exp < 0 {
        v /= 10;
        exp += 1;
    }
    u8::try_from(v).ok().map(|v| (v, exp))
}

/// The period \[us\] that 0x60C2 (value, exponent) gives, if whole microseconds.
pub fn interpolation_period_us(value: u8, exponent: i8) -> Option<u32> {
    let e = i32::from(exponent) + 6;
    if !(0..=9).contains(&e) {
        return None;
    }
    u32::try_from(u64::from(value) * 10u64.pow(e as u32)).ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn velocity_units_of_0x60a9() {
        // 0x00B44700 is rpm (maxon's and Nanotec's default), 0xFDB44700 is 0.001 rpm
        // (Synapticon's manual lists both).
        let rpm = SiVelocityUnit::from_u32(0x00B4_4700);
        assert_eq!(rpm, SiVelocityUnit::rpm(0));
        assert!((rpm.units_per_rad_s().unwrap() - 60.0 / std::f64::consts::TAU).abs() < 1e-12);
        let milli = SiVelocityUnit::rpm(-3);
        assert_eq!(milli.to_u32(), 0xFDB4_4700);
        assert!((milli.units_per_rad_s().unwrap() - 60_000.0 / std::f64::consts::TAU).abs() < 1e-9);
        let urad = SiVelocityUnit {
            prefix: -6,
            numerator: UNIT_RADIAN,
            denominator: UNIT_SECOND,
        };
        assert!((urad.units_per_rad_s().unwrap() - 1e6).abs() < 1e-6);
        assert_eq!(
            SiVelocityUnit::from_u32(0x00B5_0300).units_per_rad_s(),
            None
        );
    }

    #[test]
    fn interpolation_periods() {
        assert_eq!(interpolation_period(1000), Some((1, -3)));
        assert_eq!(interpolation_period(500), Some((5, -4)));
        assert_eq!(interpolation_period(250), Some((25, -5)));
        assert_eq!(interpolation_period(1234), None);
        assert_eq!(interpolation_period_us(1, -3), Some(1000));
        assert_eq!(interpolation_period_us(25, -5), Some(250));
        assert_eq!(interpolation_period_us(1, 5), None);
    }
}
