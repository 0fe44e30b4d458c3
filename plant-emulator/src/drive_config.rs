//! Drive scaling and identity: what a real drive's parameters and factor group would say.
//! Shared by the emulator (which behaves accordingly) and the daemon (which converts).

use serde::{Deserialize, Serialize};

/// The `[drive]` section of a config.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DriveConfig {
    /// CANopen node id of the drive, 1..=127.
    pub node_id: u8,
    /// Motor rated torque, object 0x6076 [mNm]; torques on the bus are per mille of it.
    pub rated_torque_mnm: u32,
    /// Max torque, object 0x6072 [per mille of rated torque].
    pub max_torque_permille: u16,
    /// Encoder resolution: position actual (0x6064) counts per motor revolution.
    pub encoder_counts_per_rev: u32,
    /// Velocity actual (0x606C) units per rad/s of motor velocity.
    pub velocity_units_per_rad_s: f64,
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
        if !(self.velocity_units_per_rad_s.is_finite() && self.velocity_units_per_rad_s > 0.0) {
            return err(
                "velocity_units_per_rad_s",
                self.velocity_units_per_rad_s.to_string(),
                "must be positive and finite",
            );
        }
        Ok(())
    }

    /// Rated torque [Nm].
    pub fn rated_torque_nm(&self) -> f64 {
        f64::from(self.rated_torque_mnm) / 1000.0
    }

    /// Max torque [Nm].
    pub fn max_torque_nm(&self) -> f64 {
        self.rated_torque_nm() * f64::from(self.max_torque_permille) / 1000.0
    }

    /// Motor position [rad] per count.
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
