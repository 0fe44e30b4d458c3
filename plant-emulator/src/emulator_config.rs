//! The `[emulator]` section, and the emulator's view of a whole config file.
//!
//! The emulator reads the same file as the daemon (`configs/paper-exp1.toml` works as is):
//! `[plant]`, `[drive]` and `[emulator]` are its own and fully checked; the daemon's sections
//! are accepted by name, and of them only `cycle.period_us` is used (the default of 0x1006);
//! `[cycle]` refuses a key the daemon's does not have. Any other top-level key is an error.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use can_protocol::eds::Eds;
use serde::de::IgnoredAny;
use serde::{Deserialize, Serialize};

use crate::drive_config::DriveConfig;
use crate::params::PlantParams;
use crate::physics::{InitialState, IntegratorConfig, LoadFriction};

/// How plant time advances.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Clock {
    /// Each SYNC advances the plant by exactly the cycle period (0x1006): deterministic.
    Sync,
    /// The plant follows the monotonic clock: true HIL timing.
    Wall,
}

impl std::str::FromStr for Clock {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "sync" => Ok(Self::Sync),
            "wall" => Ok(Self::Wall),
            other => Err(format!("unknown clock `{other}`: use sync or wall")),
        }
    }
}

/// Deliberate misbehaviour of the emulated drive's transmissions, for fault tests.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct FaultInjection {
    /// Fraction (0..=1) of TPDOs not sent.
    pub drop_tpdo_fraction: f64,
    /// Drop every TPDO of SYNCs number `drop_burst_start .. drop_burst_start + drop_burst_len`.
    pub drop_burst_start: u64,
    /// Length of that burst (0: none).
    pub drop_burst_len: u64,
    /// Fraction (0..=1) of TPDOs sent with one byte cut off (a wrong-length frame).
    pub corrupt_tpdo_fraction: f64,
    /// Power-cycle the drive at this SYNC number (0: never): it boots again in
    /// pre-operational with its default dictionary and CiA 402 switch on disabled, its
    /// torque off, as a real drive does after a supply dip; the load coasts on.
    pub power_cycle_at_sync: u64,
}

/// How a drive takes a change of mode (0x6060) while its controlword has halt (bit 8) set.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum UnderHalt {
    /// As at any other time (CiA 402 does not forbid it).
    #[default]
    Taken,
    /// The write is acknowledged and 0x6060 holds it, but the mode does not change: 0x6061
    /// keeps the old one (ENGEL's HBI drives: "changing the mode of operation is not
    /// allowed when the HALT bit is set").
    Ignored,
    /// The write is aborted with 0x08000022 (the present device state).
    Refused,
}

/// Behaviours in which real drives differ from each other and from the built-in drive
/// (`[emulator.quirks]`; ARCHITECTURE.md, Real drives), so that the daemon can be tried against each.
/// The defaults are the built-in drive's.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct Quirks {
    /// A change of mode takes this long \[ms\]: 0x6061 shows the new mode this long after
    /// the 0x6060 write that asked for it, and the old mode stays in effect meanwhile (a
    /// Festo CMMP-AS synchronises for 3-6 s before it shows interpolated position). 0:
    /// at once.
    pub mode_switch_ms: u32,
    /// A change of mode asked for while halt (controlword bit 8) is set.
    pub mode_change_under_halt: UnderHalt,
    /// A TPDO COB-ID write (0x1800-0x19FF sub 1) that changes bit 30 (RTR not allowed) is
    /// aborted with 0x06090030, as Roboteq's drives refuse one: a master must keep the bit
    /// as the drive has it when it invalidates and re-validates a PDO.
    pub tpdo_rtr_bit_fixed: bool,
    /// The first SDO answer after each boot comes this late \[ms\] (a drive still
    /// initialising; ros_canopen#347: a read that fails only on the first init). The
    /// requests after it are answered at once: a master that tried again gets both
    /// answers. 0: at once.
    pub first_sdo_answer_ms: u32,
    /// Each controlword takes effect this long after it came \[ms\], in the order they
    /// came: its transition shows in 0x6041 then, and the state before it stays in effect
    /// meanwhile (a drive that engages its holding brake before it disables its power
    /// stage, or releases it before it reports operation enabled: tens to a few hundred
    /// ms). A master must confirm a transition by reading the statusword until it shows,
    /// not once. 0: at once.
    pub state_change_ms: u32,
}

/// `[emulator]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EmulatorConfig {
    /// `sync` or `wall`.
    pub clock: Clock,
    /// SYNC loss: the fault reaction starts after this many periods without SYNC while
    /// operation is enabled. The default is a real drive's (a few periods; a Delta drive
    /// alarms after about two): configs for simulation on an ordinary host widen it.
    pub sync_loss_periods: u32,
    /// Integrator step.
    pub integrator: IntegratorConfig,
    /// Optional load-side friction.
    pub load_friction: LoadFriction,
    /// Initial state (default: at rest, gap centred).
    pub initial: InitialState,
    /// Standard deviation of velocity measurement noise \[rad/s\] (0: none).
    pub velocity_noise_rad_per_s: f64,
    /// Seed of the noise and fault-injection generator (runs are reproducible).
    pub seed: u64,
    /// SDO server timeout for segmented transfers \[ms\].
    pub sdo_timeout_ms: u32,
    /// Fault injection.
    pub faults: FaultInjection,
    /// How this drive differs from the built-in one in what it does with a master's
    /// requests.
    pub quirks: Quirks,
    /// Be the drive of this EDS (or DCF): its object dictionary, PDOs, limits, access and
    /// data types. Absent: the built-in dictionary. A relative path is relative to the
    /// config file.
    pub eds: Option<PathBuf>,
    /// Values of objects at boot, over the EDS's defaults (a commissioned drive's
    /// settings, or what the EDS leaves without a default): `"0x6502" = 0x3A5`,
    /// `"0x1018:01" = 0xFB`.
    pub values: BTreeMap<String, ObjectValue>,
    /// The EDS, once loaded by [`EmulatorConfig::load_eds`].
    #[serde(skip)]
    pub eds_loaded: Option<Arc<Eds>>,
}

/// A value in `[emulator.values]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum ObjectValue {
    /// Integers (any integer type).
    Integer(i64),
    /// Strings.
    Text(String),
}

/// Parses an `[emulator.values]` key: `0x6502`, `0x1018:01`, `1018sub1`.
pub fn parse_object_key(key: &str) -> Option<(u16, u8)> {
    let k = key.trim();
    let k = k
        .strip_prefix("0x")
        .or_else(|| k.strip_prefix("0X"))
        .unwrap_or(k);
    let (i, s) = match k.split_once(':') {
        Some((i, s)) => (i, Some(s)),
        None => match k.to_ascii_lowercase().split_once("sub") {
            Some((i, s)) => {
                return Some((
                    u16::from_str_radix(i, 16).ok()?,
                    u8::from_str_radix(s, 16).ok()?,
                ));
            }
            None => (k, None),
        },
    };
    let index = u16::from_str_radix(i, 16).ok()?;
    let sub = match s {
        Some(s) => u8::from_str_radix(s.strip_prefix("0x").unwrap_or(s), 16).ok()?,
        None => 0,
    };
    Some((index, sub))
}

impl EmulatorConfig {
    /// The plant advances by the period at each SYNC ([`Clock::Sync`]): its time is virtual,
    /// not the wall's.
    pub fn virtual_time(&self) -> bool {
        self.clock == Clock::Sync
    }

    /// Checks every value of `[emulator]`; the message names `emulator.key` and the value.
    pub fn validate(&self) -> Result<(), String> {
        let e = self;
        if e.sync_loss_periods == 0 {
            return Err("emulator.sync_loss_periods = 0: must be at least 1".into());
        }
        e.integrator.validate("emulator.integrator")?;
        if !(e.velocity_noise_rad_per_s.is_finite() && e.velocity_noise_rad_per_s >= 0.0) {
            return Err(format!(
                "emulator.velocity_noise_rad_per_s = {}: must be >= 0",
                e.velocity_noise_rad_per_s
            ));
        }
        for (key, v) in [
            ("drop_tpdo_fraction", e.faults.drop_tpdo_fraction),
            ("corrupt_tpdo_fraction", e.faults.corrupt_tpdo_fraction),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return Err(format!("emulator.faults.{key} = {v}: must be in 0..=1"));
            }
        }
        for (key, v) in [
            ("f_c_nm", e.load_friction.f_c_nm),
            ("f_v_nm_s_per_rad", e.load_friction.f_v_nm_s_per_rad),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(format!("emulator.load_friction.{key} = {v}: must be >= 0"));
            }
        }
        for key in e.values.keys() {
            if parse_object_key(key).is_none() {
                return Err(format!(
                    "emulator.values.\"{key}\": not an object (write \"0x6502\" or \"0x1018:01\")"
                ));
            }
        }
        Ok(())
    }

    /// Reads `eds` (relative to `base`), keeping it for every drive built from this
    /// config. Returns the reader's warnings. The error names the file and the line.
    pub fn load_eds(&mut self, base: &Path) -> Result<Vec<String>, String> {
        let Some(path) = &self.eds else {
            return Ok(Vec::new());
        };
        let path = if path.is_relative() {
            base.join(path)
        } else {
            path.clone()
        };
        let text = std::fs::read_to_string(&path)
            .map_err(|e| format!("emulator.eds: cannot read {}: {e}", path.display()))?;
        let eds = Eds::parse(&text).map_err(|e| format!("EDS {}: {e}", path.display()))?;
        let warnings = eds
            .warnings
            .iter()
            .map(|w| format!("EDS {}: {w}", path.display()))
            .collect();
        self.eds = Some(path);
        self.eds_loaded = Some(Arc::new(eds));
        Ok(warnings)
    }
}

impl Default for EmulatorConfig {
    fn default() -> Self {
        Self {
            clock: Clock::Sync,
            sync_loss_periods: 3,
            integrator: IntegratorConfig::default(),
            load_friction: LoadFriction::default(),
            initial: InitialState::default(),
            velocity_noise_rad_per_s: 0.0,
            seed: 1,
            sdo_timeout_ms: 1000,
            faults: FaultInjection::default(),
            quirks: Quirks::default(),
            eds: None,
            values: BTreeMap::new(),
            eds_loaded: None,
        }
    }
}

/// The daemon's `[cycle]` as the emulator sees it: only the period matters here, but a key
/// the daemon's `[cycle]` does not have is refused, as the daemon refuses it (a typo such
/// as `period_uss` would otherwise leave the emulator at 1000 us). The daemon's test
/// `every_table_names_a_key_it_does_not_know` holds this list to the daemon's keys.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct CyclePeriod {
    period_us: Option<u32>,
    #[serde(rename = "pace")]
    _pace: Option<IgnoredAny>,
    #[serde(rename = "feedback_timeout_us")]
    _feedback_timeout_us: Option<IgnoredAny>,
    #[serde(rename = "sync_producer")]
    _sync_producer: Option<IgnoredAny>,
    #[serde(rename = "priority")]
    _priority: Option<IgnoredAny>,
    #[serde(rename = "lock_memory")]
    _lock_memory: Option<IgnoredAny>,
    #[serde(rename = "cpu")]
    _cpu: Option<IgnoredAny>,
    #[serde(rename = "drive_cpu")]
    _drive_cpu: Option<IgnoredAny>,
    #[serde(rename = "cpu_dma_latency_us")]
    _cpu_dma_latency_us: Option<IgnoredAny>,
}

/// Everything the emulator takes from a config file.
#[derive(Clone, Debug, PartialEq)]
pub struct EmulatorFile {
    /// `[plant]`.
    pub plant: PlantParams,
    /// `[drive]`.
    pub drive: DriveConfig,
    /// `[emulator]`.
    pub emulator: EmulatorConfig,
    /// Default communication cycle period (0x1006) \[us\], from `cycle.period_us` (or 1000).
    pub period_us: u32,
    /// Log the CAN frames (`logging.frames`, default true).
    pub log_frames: bool,
    /// Log the plant's events, `/plant/event` (`logging.plant_events`, default true).
    pub log_plant_events: bool,
    /// The MCAP's segments (`logging.max_file_mb`, `max_file_s`, `keep_last`; the rest of
    /// `[logging]` is the daemon's).
    pub log_rotation: hil_log::Rotation,
    /// The MCAP's chunk compression (`logging.compression`: `zstd`, `lz4` or `none`).
    pub log_compression: hil_log::Compression,
    /// The master paces its SYNCs by virtual time (the daemon's embedded drive in `asap`):
    /// a stall of the host is no time of the run, and the drive's watches do not count it
    /// ([`crate::Drive::held_still`]). False from a config file: the standalone emulator,
    /// like a `realtime` run's drive, judges a stall of its master as a drive would.
    pub virtual_pace: bool,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Raw {
    #[serde(default)]
    plant: PlantParams,
    #[serde(default)]
    drive: DriveConfig,
    #[serde(default)]
    emulator: EmulatorConfig,
    cycle: Option<toml::Value>,
    // The daemon's sections, accepted by name and checked by the daemon.
    controller: Option<toml::Value>,
    reference: Option<toml::Value>,
    run: Option<toml::Value>,
    limits: Option<toml::Value>,
    bus: Option<toml::Value>,
    /// Read whole, as the daemon reads it: a key `[logging]` does not have is refused.
    #[serde(default)]
    logging: hil_log::LoggingConfig,
}

impl EmulatorFile {
    /// Parses and checks the emulator's sections. Errors name the key.
    pub fn parse(text: &str) -> Result<Self, String> {
        let raw: Raw = toml::from_str(text).map_err(|e| e.to_string().trim_end().to_owned())?;
        let _ = (
            &raw.controller,
            &raw.reference,
            &raw.run,
            &raw.limits,
            &raw.bus,
        );
        raw.plant.validate().map_err(|e| e.to_string())?;
        raw.drive.validate().map_err(|e| e.to_string())?;
        let period_us = match raw.cycle {
            Some(v) => v
                .try_into::<CyclePeriod>()
                .map_err(|e| format!("cycle: {e}"))?
                .period_us
                .unwrap_or(1000),
            None => 1000,
        };
        if period_us == 0 {
            return Err("cycle.period_us = 0: must be positive".into());
        }
        raw.emulator.validate()?;
        let logging = &raw.logging;
        let log_rotation = logging.rotation()?;
        Ok(Self {
            plant: raw.plant,
            drive: raw.drive,
            emulator: raw.emulator,
            period_us,
            log_frames: logging.frames,
            log_plant_events: logging.plant_events,
            log_rotation,
            log_compression: logging.compression,
            virtual_pace: false,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn daemon_sections_are_accepted_unknown_ones_are_not() {
        let f = EmulatorFile::parse(
            "[cycle]\nperiod_us = 500\npace = \"asap\"\n[controller]\ndesign = \"CM-low\"\n",
        )
        .unwrap();
        assert_eq!(f.period_us, 500);
        assert_eq!(f.plant, PlantParams::paper());
        let e = EmulatorFile::parse("[bogus]\nx = 1\n").unwrap_err();
        assert!(e.contains("bogus"), "{e}");
        // A typo in `[cycle]` is not the default period.
        let e = EmulatorFile::parse("[cycle]\nperiod_uss = 500\n").unwrap_err();
        assert!(e.starts_with("cycle:") && e.contains("period_uss"), "{e}");
        let e = EmulatorFile::parse("[emulator]\nclok = \"sync\"\n").unwrap_err();
        assert!(e.contains("clok"), "{e}");
        let e = EmulatorFile::parse("[emulator.faults]\ndrop_tpdo_fraction = 2.0\n").unwrap_err();
        assert!(e.starts_with("emulator.faults.drop_tpdo_fraction"), "{e}");
        let e = EmulatorFile::parse("[plant]\nj_l_kgm2 = -1\n").unwrap_err();
        assert!(e.starts_with("plant.j_l_kgm2"), "{e}");
        assert!(f.log_frames);
        let off = EmulatorFile::parse("[logging]\nframes = false\n").unwrap();
        assert!(!off.log_frames);
        // The TOML error shows the line, naming the key.
        let e = EmulatorFile::parse("[logging]\nframes = \"no\"\n").unwrap_err();
        assert!(
            e.contains("frames = \"no\"") && e.contains("a boolean"),
            "{e}"
        );
        assert!(f.log_plant_events && off.log_plant_events);
        let quiet = EmulatorFile::parse("[logging]\nplant_events = false\n").unwrap();
        assert!(!quiet.log_plant_events && quiet.log_frames);
        let e = EmulatorFile::parse("[logging]\nplant_events = 0\n").unwrap_err();
        assert!(e.contains("plant_events = 0"), "{e}");
        // A key [logging] does not have, as the daemon refuses it.
        let e = EmulatorFile::parse("[logging]\nplant_event = false\n").unwrap_err();
        assert!(e.contains("unknown field `plant_event`"), "{e}");
        // The daemon's own keys are [logging]'s too.
        assert!(
            EmulatorFile::parse("[logging]\non_error = \"continue\"\nchannel_capacity = 64\n")
                .is_ok()
        );
        let r =
            EmulatorFile::parse("[logging]\nmax_file_mb = 2\nmax_file_s = 0.5\nkeep_last = 3\n")
                .unwrap()
                .log_rotation;
        assert_eq!(r.max_bytes, Some(2_000_000));
        assert_eq!(r.max_duration, Some(std::time::Duration::from_millis(500)));
        assert_eq!(r.keep_last, Some(3));
        assert_eq!(f.log_compression, hil_log::Compression::Zstd);
        let none = EmulatorFile::parse("[logging]\ncompression = \"none\"\n").unwrap();
        assert_eq!(none.log_compression, hil_log::Compression::None);
        let e = EmulatorFile::parse("[logging]\ncompression = \"zip\"\n").unwrap_err();
        assert!(
            e.contains("compression = \"zip\"") && e.contains("`none`"),
            "{e}"
        );
        let e = EmulatorFile::parse("[logging]\nmax_file_s = \"x\"\n").unwrap_err();
        assert!(e.contains("max_file_s = \"x\""), "{e}");
        let e = EmulatorFile::parse("[logging]\nkeep_last = 2\n").unwrap_err();
        assert!(e.starts_with("logging.keep_last = 2: needs"), "{e}");
    }
}
