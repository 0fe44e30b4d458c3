//! Drive scaling and identity: what a real drive's parameters and factor group would say.
//! Shared by the emulator (which behaves accordingly) and the daemon (which converts).

use serde::{Deserialize, Serialize};

/// The unit of velocity actual (0x606C), as the drive is set up.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum VelocityUnit {
    /// `velocity_units_per_rad_s` units per rad/s (no SI unit).
    #[serde(rename = "factor")]
    Factor,
    /// Revolutions per minute, times 10^`velocity_prefix` (maxon's and Nanotec's default).
    #[serde(rename = "rpm")]
    Rpm,
    /// Radians per second, times 10^`velocity_prefix`.
    #[serde(rename = "rad/s")]
    RadPerS,
    /// Encoder counts per second (`encoder_counts_per_rev`).
    #[serde(rename = "counts/s")]
    CountsPerS,
}

/// Where the controller's velocity comes from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum VelocitySource {
    /// The drive's velocity actual 0x606C (TPDO2).
    Drive,
    /// Differences of position actual over the cycle period: for drives whose velocity
    /// unit is coarse (1 rpm is 0.105 rad/s, the size of the paper's Stribeck velocity).
    Position,
}

/// What to do when the drive's identity (0x1018) or device type (0x1000) is not the one
/// expected.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum IdentityPolicy {
    /// Log expected and actual, and go on.
    Warn,
    /// Stop the bring-up with an error naming both.
    Refuse,
}

/// `[drive.expect]`: the drive this config was written for (each key optional).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExpectedIdentity {
    /// 0x1000 device type.
    pub device_type: Option<u32>,
    /// 0x1018:01 vendor-ID.
    pub vendor_id: Option<u32>,
    /// 0x1018:02 product code.
    pub product_code: Option<u32>,
    /// 0x1018:03 revision number.
    pub revision: Option<u32>,
    /// `warn` (default) or `refuse`.
    #[serde(default = "default_policy")]
    pub policy: IdentityPolicy,
}

fn default_policy() -> IdentityPolicy {
    IdentityPolicy::Warn
}

/// The `[drive]` section of a config.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DriveConfig {
    /// CANopen node id of the drive, 1..=127.
    pub node_id: u8,
    /// Motor rated torque, object 0x6076 \[mNm\]; torques on the bus are per mille of it.
    pub rated_torque_mnm: u32,
    /// Max torque, object 0x6072 [per mille of rated torque].
    pub max_torque_permille: u16,
    /// Encoder resolution: position actual (0x6064) counts per motor revolution.
    pub encoder_counts_per_rev: u32,
    /// Velocity actual (0x606C) units per rad/s of motor velocity, for
    /// `velocity_unit = "factor"`.
    pub velocity_units_per_rad_s: f64,
    /// The unit of 0x606C: `factor`, `rpm`, `rad/s` or `counts/s`.
    pub velocity_unit: VelocityUnit,
    /// Power of ten of an `rpm` or `rad/s` unit (-3: 0.001 rpm). Absent: the daemon sets
    /// 0.001 where the drive's 0x60A9 is writable, else takes the drive's own (0 without
    /// 0x60A9).
    pub velocity_prefix: Option<i8>,
    /// The controller's velocity: `drive` (0x606C) or `position` (differences).
    pub velocity_feedback: VelocitySource,
    /// The daemon writes this to 0x6072 at bring-up where the drive has it writable (to
    /// raise a drive's low factory limit); absent: the drive's own limit is kept.
    pub write_max_torque_permille: Option<u16>,
    /// The drive this config expects.
    pub expect: Option<ExpectedIdentity>,
}

impl Default for DriveConfig {
    fn default() -> Self {
        Self {
            node_id: 1,
            // 10 Nm rated, 300 % max: the paper's loop needs a few Nm.
            rated_torque_mnm: 10_000,
            max_torque_permille: 3000,
            // 2^20 counts/rev: 6 urad, far below the paper's 1 mrad backlash.
            encoder_counts_per_rev: 1 << 20,
            // 0x606C in urad/s.
            velocity_units_per_rad_s: 1e6,
            velocity_unit: VelocityUnit::Factor,
            velocity_prefix: None,
            velocity_feedback: VelocitySource::Drive,
            write_max_torque_permille: None,
            expect: None,
        }
    }
}

/// A drive parameter out of range, naming the key.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("drive.{key} = {value}: {reason}")]
pub struct DriveConfigError {
    /// The key.
    pub key: &'static str,
    /// The value, as text.
    pub value: String,
    /// What is wrong.
    pub reason: &'static str,
}

impl DriveConfig {
    /// Checks ranges; the first violation names its key.
    pub fn validate(&self) -> Result<(), DriveConfigError> {
        let err = |key, value: String, reason| Err(DriveConfigError { key, value, reason });
        if !(1..=127).contains(&self.node_id) {
            return err(
                "node_id",
                self.node_id.to_string(),
                "must be a CANopen node id 1..=127",
            );
        }
        if self.rated_torque_mnm == 0 {
            return err("rated_torque_mnm", "0".into(), "must be positive");
        }
        if self.max_torque_permille == 0 {
            return err("max_torque_permille", "0".into(), "must be positive");
        }
        if self.encoder_counts_per_rev < 4 {
            return err(
                "encoder_counts_per_rev",
                self.encoder_counts_per_rev.to_string(),
                "must be at least 4",
            );
        }
        if let Some(p) = self.velocity_prefix
            && !(-9..=3).contains(&p)
        {
            return err(
                "velocity_prefix",
                p.to_string(),
                "must be a power of ten in -9..=3",
            );
        }
        if self.velocity_prefix.is_some()
            && !matches!(
                self.velocity_unit,
                VelocityUnit::Rpm | VelocityUnit::RadPerS
            )
        {
            return err(
                "velocity_prefix",
                format!("{:?}", self.velocity_prefix),
                "applies to velocity_unit = \"rpm\" or \"rad/s\" only",
            );
        }
        if self.write_max_torque_permille == Some(0) {
            return err("write_max_torque_permille", "0".into(), "must be positive");
        }
        if !(self.velocity_units_per_rad_s.is_finite() && self.velocity_units_per_rad_s > 0.0) {
            return err(
                "velocity_units_per_rad_s",
                self.velocity_units_per_rad_s.to_string(),
                "must be positive and finite",
            );
        }
        Ok(())
    }

    /// 0x606C units per rad/s as the config states them (the prefix defaulting to 0).
    pub fn velocity_scale(&self) -> f64 {
        self.velocity_scale_with(self.velocity_prefix.unwrap_or(0))
    }

    /// 0x606C units per rad/s for an SI unit with power of ten `prefix`.
    pub fn velocity_scale_with(&self, prefix: i8) -> f64 {
        let p = 10f64.powi(-i32::from(prefix));
        match self.velocity_unit {
            VelocityUnit::Factor => self.velocity_units_per_rad_s,
            VelocityUnit::Rpm => 60.0 / std::f64::consts::TAU * p,
            VelocityUnit::RadPerS => p,
            VelocityUnit::CountsPerS => {
                f64::from(self.encoder_counts_per_rev) / std::f64::consts::TAU
            }
        }
    }

    /// The 0x60A9 value of an SI velocity unit with power of ten `prefix`; `None` for
    /// `factor` and `counts/s`.
    pub fn si_velocity_unit(&self, prefix: i8) -> Option<crate::profile::SiVelocityUnit> {
        use crate::profile::{SiVelocityUnit, UNIT_RADIAN, UNIT_SECOND};
        match self.velocity_unit {
            VelocityUnit::Rpm => Some(SiVelocityUnit::rpm(prefix)),
            VelocityUnit::RadPerS => Some(SiVelocityUnit {
                prefix,
                numerator: UNIT_RADIAN,
                denominator: UNIT_SECOND,
            }),
            VelocityUnit::Factor | VelocityUnit::CountsPerS => None,
        }
    }

    /// Rated torque \[Nm\].
    pub fn rated_torque_nm(&self) -> f64 {
        f64::from(self.rated_torque_mnm) / 1000.0
    }

    /// Max torque \[Nm\].
    pub fn max_torque_nm(&self) -> f64 {
        self.rated_torque_nm() * f64::from(self.max_torque_permille) / 1000.0
    }

    /// Motor position \[rad\] per count.
    pub fn rad_per_count(&self) -> f64 {
        std::f64::consts::TAU / f64::from(self.encoder_counts_per_rev)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_scale() {
        let d = DriveConfig::default();
        d.validate().unwrap();
        assert_eq!(d.max_torque_nm(), 30.0);
        assert!((d.rad_per_count() * f64::from(1u32 << 20) - std::f64::consts::TAU).abs() < 1e-12);
    }

    #[test]
    fn node_id_out_of_range_is_named() {
        let d = DriveConfig {
            node_id: 128,
            ..DriveConfig::default()
        };
        assert_eq!(d.validate().unwrap_err().key, "node_id");
    }
}
