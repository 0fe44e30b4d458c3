//! Makers whose drives give an object in another unit than CiA 402 says, known by their
//! vendor ID (0x1018:01) and, where needed, product code (0x1018:02): one table, each entry
//! with its evidence. The daemon scales its torque commands by it and the emulator, loaded
//! with such a maker's file, behaves as that drive.
//!
//! CiA 402 gives 0x6076 motor rated torque in mNm, the unit every per-mille torque
//! (0x6071, 0x6072, 0x6077) refers to. A master that trusts the profile on a drive that
//! keeps 0x6076 in uNm commands torques 1 000 times too small.

use crate::profile::index;

/// The unit a drive gives its 0x6076 motor rated torque in.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub enum TorqueUnit {
    /// mNm, as CiA 402 says.
    #[default]
    #[serde(rename = "mNm")]
    MilliNewtonMetre,
    /// uNm (maxon).
    #[serde(rename = "uNm")]
    MicroNewtonMetre,
}

impl TorqueUnit {
    /// Newton-metres per unit.
    pub fn nm_per_unit(self) -> f64 {
        match self {
            Self::MilliNewtonMetre => 1e-3,
            Self::MicroNewtonMetre => 1e-6,
        }
    }

    /// The unit's symbol.
    pub fn symbol(self) -> &'static str {
        match self {
            Self::MilliNewtonMetre => "mNm",
            Self::MicroNewtonMetre => "uNm",
        }
    }
}

impl std::fmt::Display for TorqueUnit {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.symbol())
    }
}

/// Where a maker keeps the motor data that give the rated torque a second time: rated
/// current times torque constant.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MotorData {
    /// The motor's rated (nominal) current, `index:sub`.
    pub rated_current: (u16, u8),
    /// Amperes per unit of it.
    pub amperes_per_unit: f64,
    /// The torque constant, `index:sub`.
    pub torque_constant: (u16, u8),
    /// Nm/A per unit of it.
    pub nm_per_a_per_unit: f64,
}

/// One maker's units, and why the table says so.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Maker {
    /// The maker.
    pub name: &'static str,
    /// Its CiA vendor ID (0x1018:01).
    pub vendor_id: u32,
    /// The product codes (0x1018:02) the entry holds for, as (mask, value); `None`: all.
    pub products: Option<(u32, u32)>,
    /// The unit of 0x6076.
    pub rated_torque: TorqueUnit,
    /// The maker's motor data objects, for the cross-check.
    pub motor_data: Option<MotorData>,
    /// Where the entry comes from.
    pub evidence: &'static str,
}

/// The makers known to differ from the profile.
pub const MAKERS: &[Maker] = &[Maker {
    name: "maxon",
    vendor_id: 0x0000_00FB,
    products: None,
    rated_torque: TorqueUnit::MicroNewtonMetre,
    motor_data: Some(MotorData {
        rated_current: (0x3001, 1),
        amperes_per_unit: 1e-3,
        torque_constant: (0x3001, 5),
        nm_per_a_per_unit: 1e-6,
    }),
    evidence: "maxon's EPOS4 firmware specification gives 0x6076 in uNm, 0x3001:01 nominal current in mA and 0x3001:05 torque constant in uNm/A; a DCF saved from an EPOS4 50/15 holds 4 760 mA x 107 746 uNm/A = 512 871 uNm = 0x6076",
}];

/// The profile's units (CiA 402), for drives of no listed maker.
pub const PROFILE: Maker = Maker {
    name: "CiA 402",
    vendor_id: 0,
    products: None,
    rated_torque: TorqueUnit::MilliNewtonMetre,
    motor_data: None,
    evidence: "CiA 402: 0x6076 motor rated torque in mNm",
};

/// CiA 402's 0x6075 motor rated current \[mA\], which a drive of any maker may have.
pub const PROFILE_RATED_CURRENT: (u16, u8) = (index::RATED_CURRENT, 0);

/// The units of a drive with this identity: its maker's entry, else the profile's.
pub fn units_of(vendor_id: Option<u32>, product_code: Option<u32>) -> &'static Maker {
    MAKERS
        .iter()
        .find(|m| {
            Some(m.vendor_id) == vendor_id
                && m.products
                    .is_none_or(|(mask, value)| product_code.is_some_and(|p| p & mask == value))
        })
        .unwrap_or(&PROFILE)
}

impl Maker {
    /// The objects beyond the profile's that its cross-check reads.
    pub fn objects(&self) -> Vec<(u16, u8)> {
        self.motor_data
            .iter()
            .flat_map(|m| [m.rated_current, m.torque_constant])
            .collect()
    }

    /// True for the profile's own units.
    pub fn is_profile(&self) -> bool {
        self.vendor_id == 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn maxon_by_vendor_id_in_micro_newton_metres_others_the_profile() {
        let m = units_of(Some(0xFB), Some(0x6150_0000));
        assert_eq!(m.name, "maxon");
        assert_eq!(m.rated_torque, TorqueUnit::MicroNewtonMetre);
        // The EPOS4 50/15's DCF: 0x6076 = 512 871 uNm is 0.513 Nm, and nominal current
        // times torque constant gives it again.
        assert!((512_871.0 * m.rated_torque.nm_per_unit() - 0.512_871).abs() < 1e-12);
        let d = m.motor_data.unwrap();
        let again = 4760.0 * d.amperes_per_unit * 107_746.0 * d.nm_per_a_per_unit;
        assert!((again - 0.512_871).abs() < 1e-6, "{again}");
        assert_eq!(m.objects(), vec![(0x3001, 1), (0x3001, 5)]);
        for (vendor, product) in [(Some(0x26C), Some(0x11)), (Some(0x1A3), None), (None, None)] {
            let p = units_of(vendor, product);
            assert!(p.is_profile());
            assert_eq!(p.rated_torque, TorqueUnit::MilliNewtonMetre);
        }
    }
}
