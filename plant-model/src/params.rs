//! The plant's parameters (seed section 4) and what follows from them: the linearised
//! friction of seed eqs. (5)-(10) and the four partitions of eqs. (11)-(14).

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

/// Mechanical parameters of the geared load. Every field defaults to the seed paper's
/// section 4 value, so a config may give only what differs.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlantParams {
    /// Motor-side inertia J_M \[kg m^2\] (paper: 0.01).
    pub j_m_kgm2: f64,
    /// Load inertia J_L \[kg m^2\] (paper: 0.5).
    pub j_l_kgm2: f64,
    /// Gear ratio K_G, qdot_L = qdot_M / K_G (paper: 5).
    pub gear_ratio: f64,
    /// Backlash half-gap beta [rad, motor side]: |K_G q_L - q_M| <= beta (paper: 0.001).
    pub backlash_rad: f64,
    /// Coulomb friction F_C \[Nm\] (paper: 0.5; the paper's list calls it F_S twice).
    pub f_c_nm: f64,
    /// Static friction F_S \[Nm\] (paper: 1.5).
    pub f_s_nm: f64,
    /// Viscous friction F_V \[Nm s/rad\] (paper: 0.1).
    pub f_v_nm_s_per_rad: f64,
    /// Stribeck velocity qdot_S \[rad/s\] (paper: 0.1).
    pub qdot_s_rad_per_s: f64,
    /// Upper end of the linearisation domain qdot_Mmax \[rad/s\]; infinite in the paper.
    /// In TOML: a number, or the string "inf".
    #[serde(with = "maybe_infinite")]
    pub qdot_m_max_rad_per_s: f64,
}

impl Default for PlantParams {
    fn default() -> Self {
        Self::paper()
    }
}

/// A parameter out of range, naming the key and the value.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("plant.{key} = {value}: {reason}")]
pub struct ParamError {
    /// The config key.
    pub key: &'static str,
    /// Its value.
    pub value: f64,
    /// What is wrong.
    pub reason: &'static str,
}

impl PlantParams {
    /// The seed paper's section 4 parameters.
    pub fn paper() -> Self {
        Self {
            j_m_kgm2: 0.01,
            j_l_kgm2: 0.5,
            gear_ratio: 5.0,
            backlash_rad: 0.001,
            f_c_nm: 0.5,
            f_s_nm: 1.5,
            f_v_nm_s_per_rad: 0.1,
            qdot_s_rad_per_s: 0.1,
            qdot_m_max_rad_per_s: f64::INFINITY,
        }
    }

    /// Checks every parameter; the first violation is returned, naming its key.
    pub fn validate(&self) -> Result<(), ParamError> {
        let positive = [
            ("j_m_kgm2", self.j_m_kgm2),
            ("j_l_kgm2", self.j_l_kgm2),
            ("gear_ratio", self.gear_ratio),
            ("qdot_s_rad_per_s", self.qdot_s_rad_per_s),
            ("qdot_m_max_rad_per_s", self.qdot_m_max_rad_per_s),
        ];
        for (key, value) in positive {
            if value.is_nan() || value <= 0.0 {
                return Err(ParamError {
                    key,
                    value,
                    reason: "must be positive",
                });
            }
        }
        let non_negative = [
            ("backlash_rad", self.backlash_rad),
            ("f_c_nm", self.f_c_nm),
            ("f_s_nm", self.f_s_nm),
            ("f_v_nm_s_per_rad", self.f_v_nm_s_per_rad),
        ];
        for (key, value) in non_negative {
            if !value.is_finite() || value < 0.0 {
                return Err(ParamError {
                    key,
                    value,
                    reason: "must be finite and >= 0",
                });
            }
        }
        if self.f_s_nm < self.f_c_nm {
            return Err(ParamError {
                key: "f_s_nm",
                value: self.f_s_nm,
                reason: "static friction must be at least the Coulomb friction f_c_nm",
            });
        }
        for (key, value) in [
            ("j_m_kgm2", self.j_m_kgm2),
            ("j_l_kgm2", self.j_l_kgm2),
            ("gear_ratio", self.gear_ratio),
            ("qdot_s_rad_per_s", self.qdot_s_rad_per_s),
        ] {
            if !value.is_finite() {
                return Err(ParamError {
                    key,
                    value,
                    reason: "must be finite",
                });
            }
        }
        Ok(())
    }

    /// Inertia seen by the motor in contact mode, J_M + J_L / K_G^2 (seed eq. 3).
    pub fn j_contact(&self) -> f64 {
        self.j_m_kgm2 + self.j_l_kgm2 / (self.gear_ratio * self.gear_ratio)
    }

    /// Seed eq. (1) for a moving motor: Stribeck curve plus viscous friction.
    pub fn stribeck(&self, qdot: f64) -> f64 {
        let mag =
            self.f_c_nm + (self.f_s_nm - self.f_c_nm) * (-qdot.abs() / self.qdot_s_rad_per_s).exp();
        mag * qdot.signum() + self.f_v_nm_s_per_rad * qdot
    }

    /// The linearised friction of seed eqs. (5)-(9).
    pub fn linearised_friction(&self) -> LinearisedFriction {
        let drop = (self.f_s_nm - self.f_c_nm) / self.qdot_s_rad_per_s;
        // d1+: tangent at 0+ (eq. 5).
        let a1 = self.f_s_nm;
        let b1 = self.f_v_nm_s_per_rad - drop;
        // d2+: tangent at qdot_Mmax (eq. 6); as qdot_Mmax -> inf it is F_C + F_V qdot.
        let qmax = self.qdot_m_max_rad_per_s;
        let (a2, b2) = if qmax.is_infinite() {
            (self.f_c_nm, self.f_v_nm_s_per_rad)
        } else {
            let b2 = self.f_v_nm_s_per_rad - drop * (-qmax / self.qdot_s_rad_per_s).exp();
            (self.stribeck(qmax) - b2 * qmax, b2)
        };
        let qdot_sw = if b2 > b1 { (a1 - a2) / (b2 - b1) } else { 0.0 };
        LinearisedFriction {
            a1,
            b1,
            a2,
            b2,
            qdot_sw,
        }
    }
}

/// Serde for an `f64` that may be written `"inf"` (TOML has no infinity literal that
/// reads well): a number or the string "inf".
pub mod maybe_infinite {
    use serde::{Deserialize, Deserializer, Serializer};

    #[derive(Deserialize)]
    #[serde(untagged)]
    enum Raw {
        Number(f64),
        Text(String),
    }

    /// Infinity as "inf", anything else as a number.
    pub fn serialize<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
        if v.is_infinite() {
            s.serialize_str("inf")
        } else {
            s.serialize_f64(*v)
        }
    }

    /// A number, or "inf".
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        match Raw::deserialize(d)? {
            Raw::Number(n) => Ok(n),
            Raw::Text(t) if t == "inf" => Ok(f64::INFINITY),
            Raw::Text(t) => Err(serde::de::Error::custom(format!(
                "expected a number or \"inf\", got \"{t}\""
            ))),
        }
    }
}

/// Two-line approximation of the Stribeck curve for qdot > 0 (seed eq. 10 extends it to
/// negative velocity by odd symmetry): `a1 + b1 qdot` up to `qdot_sw`, `a2 + b2 qdot` above.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct LinearisedFriction {
    /// Offset of d1+ (= F_S).
    pub a1: f64,
    /// Slope of d1+ (negative: the Stribeck drop).
    pub b1: f64,
    /// Offset of d2+.
    pub a2: f64,
    /// Slope of d2+.
    pub b2: f64,
    /// Switching velocity, eq. (9).
    pub qdot_sw: f64,
}

impl LinearisedFriction {
    /// Eq. (10).
    pub fn torque(&self, qdot: f64) -> f64 {
        let (a, b) = if qdot.abs() <= self.qdot_sw {
            (self.a1, self.b1)
        } else {
            (self.a2, self.b2)
        };
        a * qdot.signum() + b * qdot
    }
}

/// Contact (motor and load move together) or backlash (the load coasts).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize, schemars::JsonSchema)]
pub enum BacklashMode {
    /// Inside the gap.
    Backlash,
    /// In contact; the inertia is J_M + J_L / K_G^2.
    Contact,
}

/// Below or above the switching velocity qdot_Msw.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize, schemars::JsonSchema)]
pub enum VelocityRegime {
    /// |qdot_M| <= qdot_Msw: the Stribeck (negative slope) line d1.
    Low,
    /// |qdot_M| > qdot_Msw: the viscous line d2.
    High,
}

/// One of the four submodels of seed eqs. (11)-(14).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize, schemars::JsonSchema)]
pub enum Partition {
    /// Eq. (11): backlash mode, low velocity.
    #[serde(rename = "BM-low")]
    BacklashLow,
    /// Eq. (12): backlash mode, high velocity.
    #[serde(rename = "BM-high")]
    BacklashHigh,
    /// Eq. (13): contact mode, low velocity.
    #[serde(rename = "CM-low")]
    ContactLow,
    /// Eq. (14): contact mode, high velocity.
    #[serde(rename = "CM-high")]
    ContactHigh,
}

impl BacklashMode {
    /// For plots: 0 backlash, 1 contact.
    pub fn code(self) -> u8 {
        self as u8
    }
}

impl VelocityRegime {
    /// For plots: 0 low, 1 high.
    pub fn code(self) -> u8 {
        self as u8
    }
}

impl Partition {
    /// For plots, in the paper's order (11)-(14): 0 BM-low, 1 BM-high, 2 CM-low, 3 CM-high.
    pub fn code(self) -> u8 {
        self as u8
    }

    /// All four, in the paper's order (11)-(14).
    pub const ALL: [Partition; 4] = [
        Self::BacklashLow,
        Self::BacklashHigh,
        Self::ContactLow,
        Self::ContactHigh,
    ];

    /// The partition of a mode and regime.
    pub fn of(mode: BacklashMode, regime: VelocityRegime) -> Self {
        match (mode, regime) {
            (BacklashMode::Backlash, VelocityRegime::Low) => Self::BacklashLow,
            (BacklashMode::Backlash, VelocityRegime::High) => Self::BacklashHigh,
            (BacklashMode::Contact, VelocityRegime::Low) => Self::ContactLow,
            (BacklashMode::Contact, VelocityRegime::High) => Self::ContactHigh,
        }
    }

    /// The CLI and JSON name: `BM-low`, `BM-high`, `CM-low`, `CM-high`.
    pub fn name(self) -> &'static str {
        match self {
            Self::BacklashLow => "BM-low",
            Self::BacklashHigh => "BM-high",
            Self::ContactLow => "CM-low",
            Self::ContactHigh => "CM-high",
        }
    }

    /// Backlash or contact.
    pub fn mode(self) -> BacklashMode {
        match self {
            Self::BacklashLow | Self::BacklashHigh => BacklashMode::Backlash,
            Self::ContactLow | Self::ContactHigh => BacklashMode::Contact,
        }
    }

    /// Low or high velocity.
    pub fn regime(self) -> VelocityRegime {
        match self {
            Self::BacklashLow | Self::ContactLow => VelocityRegime::Low,
            Self::BacklashHigh | Self::ContactHigh => VelocityRegime::High,
        }
    }

    /// The submodel's inertia J, damping b and friction offset a (eqs. 11-14).
    pub fn submodel(self, plant: &PlantParams) -> Submodel {
        let f = plant.linearised_friction();
        let j = match self.mode() {
            BacklashMode::Backlash => plant.j_m_kgm2,
            BacklashMode::Contact => plant.j_contact(),
        };
        let (a, b) = match self.regime() {
            VelocityRegime::Low => (f.a1, f.b1),
            VelocityRegime::High => (f.a2, f.b2),
        };
        Submodel { j, b, a }
    }
}

impl fmt::Display for Partition {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// An unknown partition name.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("unknown partition `{0}`: use BM-low, BM-high, CM-low or CM-high")]
pub struct UnknownPartition(pub String);

impl FromStr for Partition {
    type Err = UnknownPartition;
    fn from_str(s: &str) -> Result<Self, UnknownPartition> {
        Self::ALL
            .into_iter()
            .find(|p| p.name().eq_ignore_ascii_case(s))
            .ok_or_else(|| UnknownPartition(s.to_owned()))
    }
}

/// A linear submodel J qdd + b qd = tau - a sign(qd).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Submodel {
    /// Inertia \[kg m^2\].
    pub j: f64,
    /// Linear damping \[Nm s/rad\] (negative in the Stribeck regime).
    pub b: f64,
    /// Friction offset \[Nm\].
    pub a: f64,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_linearisation() {
        // Eqs. (5)-(9) with the paper's parameters and qdot_Mmax -> inf:
        // a1 = F_S = 1.5, b1 = F_V - (F_S-F_C)/qdot_S = -9.9, a2 = F_C = 0.5, b2 = F_V = 0.1,
        // qdot_Msw = (1.5 - 0.5) / (0.1 + 9.9) = 0.1.
        let f = PlantParams::paper().linearised_friction();
        assert!((f.a1 - 1.5).abs() < 1e-12 && (f.b1 + 9.9).abs() < 1e-12);
        assert!((f.a2 - 0.5).abs() < 1e-12 && (f.b2 - 0.1).abs() < 1e-12);
        assert!((f.qdot_sw - 0.1).abs() < 1e-12);
        assert!((PlantParams::paper().j_contact() - 0.03).abs() < 1e-15);
    }

    #[test]
    fn finite_qdot_max_tangent_touches_the_curve() {
        let p = PlantParams {
            qdot_m_max_rad_per_s: 2.0,
            ..PlantParams::paper()
        };
        let f = p.linearised_friction();
        assert!((f.a2 + f.b2 * 2.0 - p.stribeck(2.0)).abs() < 1e-12);
        assert!(f.qdot_sw > 0.0 && f.qdot_sw < 2.0);
    }

    #[test]
    fn partitions_by_name_and_submodel() {
        assert_eq!("cm-low".parse::<Partition>(), Ok(Partition::ContactLow));
        assert!("XM-low".parse::<Partition>().is_err());
        let s = Partition::BacklashHigh.submodel(&PlantParams::paper());
        assert_eq!((s.j, s.b, s.a), (0.01, 0.1, 0.5));
    }

    #[test]
    fn validation_names_the_key() {
        let bad = PlantParams {
            j_m_kgm2: -0.01,
            ..PlantParams::paper()
        };
        assert_eq!(bad.validate().unwrap_err().key, "j_m_kgm2");
        let bad = PlantParams {
            f_s_nm: 0.2,
            ..PlantParams::paper()
        };
        assert_eq!(bad.validate().unwrap_err().key, "f_s_nm");
        assert!(PlantParams::paper().validate().is_ok());
    }

    #[test]
    fn toml_defaults_and_inf() {
        let p: PlantParams =
            toml::from_str("j_l_kgm2 = 0.25\nqdot_m_max_rad_per_s = \"inf\"").unwrap();
        assert_eq!(
            p,
            PlantParams {
                j_l_kgm2: 0.25,
                ..PlantParams::paper()
            }
        );
        let e = toml::from_str::<PlantParams>("j_x = 1")
            .unwrap_err()
            .to_string();
        assert!(e.contains("j_x"), "{e}");
    }
}
