//! The config file: one TOML format for `design` and `run`, and the emulator reads the
//! sections it shares (`[plant]`, `[drive]`, `[emulator]`) from the same file.
//!
//! Unknown keys are errors naming the key (serde's `deny_unknown_fields`, with the line);
//! out-of-range values are errors naming `section.key` and the value. Values a config
//! leaves out of `[plant]` come from the seed paper.

use std::path::{Path, PathBuf};

use can_protocol::drive_config::DriveConfig;
use plant_model::{Partition, PlantParams};
use serde::{Deserialize, Serialize};

use crate::design::{Gains, Weights};

/// A whole config file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// The geared load (seed section 4 defaults).
    #[serde(default)]
    pub plant: PlantParams,
    /// Drive identity and scaling.
    #[serde(default)]
    pub drive: DriveConfig,
    /// The control cycle (required: `period_us`).
    pub cycle: CycleConfig,
    /// Where the gains come from (required).
    pub controller: ControllerConfig,
    /// The position reference.
    #[serde(default)]
    pub reference: ReferenceConfig,
    /// How long a run lasts.
    #[serde(default)]
    pub run: RunConfig,
    /// Safety limits and supervision timeouts.
    #[serde(default)]
    pub limits: LimitsConfig,
    /// Where the drive is.
    #[serde(default)]
    pub bus: BusConfig,
    /// Where the log goes.
    #[serde(default)]
    pub logging: LoggingConfig,
    /// The embedded emulator (used when no interface is given).
    #[serde(default)]
    pub emulator: plant_emulator::EmulatorConfig,
    /// The `[drive]` keys the file sets (a default is not a drive's data: the bring-up
    /// uses only these as fallbacks for objects a drive lacks).
    #[serde(skip)]
    pub drive_keys: std::collections::BTreeSet<String>,
}

/// `[limits]`: what ends a run in a safe stop, and how long the daemon waits.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LimitsConfig {
    /// |q_M| above this stops the run \[rad\].
    pub max_position_rad: f64,
    /// |qdot_M| above this stops the run \[rad/s\].
    pub max_velocity_rad_per_s: f64,
    /// This many consecutive cycles without feedback stop the run; unset: see
    /// [`LimitsConfig::max_missed`].
    pub max_missed_feedback: Option<u32>,
    /// Torque command limit \[Nm\]; `None`: the drive's max torque (0x6072 x 0x6076).
    pub torque_limit_nm: Option<f64>,
    /// The drive's heartbeat period (0x1017) \[ms\]; lost after 3 periods.
    pub drive_heartbeat_ms: u16,
    /// The daemon's own heartbeat period \[ms\]; the drive's consumer (0x1016) times out
    /// after 3 periods.
    pub master_heartbeat_ms: u16,
    /// Each bring-up step waits at most this long \[ms\] (boot-up, each CiA 402 transition).
    pub bringup_timeout_ms: u32,
    /// After the mode is set, 0x6061 is awaited this long to show cyclic synchronous
    /// torque \[ms\]: some drives take seconds to change mode (a Festo CMMP-AS 3-6 s).
    pub mode_switch_timeout_ms: u32,
    /// Each SDO answer is awaited this long \[ms\]: real drives answer within tens of ms,
    /// slower just after a reset.
    pub sdo_timeout_ms: u32,
    /// An SDO transfer that timed out is tried again this many times.
    pub sdo_retries: u32,
    /// The safe stop waits at most this long for the drive to confirm \[ms\].
    pub stop_timeout_ms: u32,
    /// This many cycles in a row losing a frame to a full transmit queue (ENOBUFS) stop
    /// the run (`tx_queue_full`); fewer are counted and ridden out.
    pub max_tx_queue_full: u32,
}

/// The consecutive cycles without feedback that stop a run on a drive on a bus: a real
/// drive faults after a few missed SYNCs.
pub const MAX_MISSED_FEEDBACK: u32 = 5;

impl LimitsConfig {
    /// The consecutive cycles without feedback that stop the run: the config's
    /// `max_missed_feedback`; where it sets none, [`MAX_MISSED_FEEDBACK`] for a drive on a
    /// bus, and for the embedded emulated drive its own SYNC-loss window
    /// (`embedded_sync_loss`, `emulator.sync_loss_periods`). That drive is a simulation on
    /// the daemon's host: a cycle it missed is a period the host did not give its thread
    /// (the report's `missed_feedback` and `steal_ms` say how many, and how much the
    /// hypervisor took), and it rides out as many as it is told to.
    pub fn max_missed(&self, embedded_sync_loss: Option<u32>) -> u32 {
        self.max_missed_feedback
            .or(embedded_sync_loss)
            .unwrap_or(MAX_MISSED_FEEDBACK)
    }
}

impl Default for LimitsConfig {
    fn default() -> Self {
        Self {
            max_position_rad: 100.0,
            max_velocity_rad_per_s: 200.0,
            max_missed_feedback: None,
            torque_limit_nm: None,
            drive_heartbeat_ms: 100,
            master_heartbeat_ms: 100,
            bringup_timeout_ms: 3000,
            mode_switch_timeout_ms: 10_000,
            sdo_timeout_ms: 500,
            sdo_retries: 1,
            stop_timeout_ms: 1000,
            max_tx_queue_full: 5,
        }
    }
}

/// `[bus]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BusConfig {
    /// SocketCAN interface of the drive; absent: the embedded in-process emulator.
    pub iface: Option<String>,
    /// The daemon's own node id (its heartbeat is 0x700 + this).
    pub master_node_id: u8,
    /// In-process bus only: charge each frame its wire time at `bitrate`.
    pub wire_model: bool,
    /// Bitrate of the wire-time model [bit/s].
    pub bitrate: u32,
    /// The controller going error-passive stops the run (`error_passive`); otherwise it
    /// is a warning, counted. Bus-off always stops it.
    pub stop_on_error_passive: bool,
}

impl Default for BusConfig {
    fn default() -> Self {
        Self {
            iface: None,
            master_node_id: 127,
            wire_model: false,
            bitrate: 1_000_000,
            stop_on_error_passive: false,
        }
    }
}

pub use hil_log::{LoggingConfig, OnLogError};

/// How the cycle is paced.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Pace {
    /// Absolute deadlines at the period on the monotonic clock.
    Realtime,
    /// The next SYNC as soon as the cycle is done (virtual time, with the `sync` clock).
    Asap,
    /// As `asap`, but the embedded emulated drive runs on the cycle thread itself after
    /// bring-up: no thread hand-over per frame (batch simulation; embedded drive only).
    Lockstep,
}

/// `[cycle]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CycleConfig {
    /// Cycle (SYNC) period \[us\]; written to the drive's 0x1006.
    pub period_us: u32,
    /// Pacing (default `realtime`).
    #[serde(default = "default_pace")]
    pub pace: Pace,
    /// How long after SYNC the feedback may arrive \[us\]; default 80 % of the period in
    /// `realtime`, 100 periods in `asap` (virtual time: no reason to be strict). No SYNC goes
    /// out while the daemon waits, so this must stay inside the drive's SYNC-loss window.
    pub feedback_timeout_us: Option<u32>,
    /// The daemon sends SYNC (true, default) or follows another producer's SYNC.
    #[serde(default = "default_true")]
    pub sync_producer: bool,
    /// SCHED_FIFO priority of the cycle thread (1-99); a warning if not permitted.
    pub priority: Option<i32>,
    /// mlockall the process; a warning if not permitted.
    #[serde(default)]
    pub lock_memory: bool,
    /// Pin the cycle thread to this CPU (an isolated core on a bench PC: `isolcpus=`);
    /// absent: wherever the scheduler puts it.
    #[serde(default)]
    pub cpu: Option<usize>,
    /// Pin the embedded emulated drive's thread to this CPU (it stands for a drive's own
    /// processor, and the cycle waits on it); absent: wherever the scheduler puts it. With
    /// `priority` it runs SCHED_FIFO one below the cycle thread.
    #[serde(default)]
    pub drive_cpu: Option<usize>,
    /// The CPU wake-up latency the run asks the kernel's power management for, held for the
    /// whole run (`/dev/cpu_dma_latency`, as cyclictest does): 0 keeps the cores out of deep
    /// idle states, whose exit delays every wake-up (on this kind of VM, by about 50 us at
    /// the median). Absent: not asked (the machine's default).
    #[serde(default)]
    pub cpu_dma_latency_us: Option<u32>,
}

fn default_true() -> bool {
    true
}

fn default_pace() -> Pace {
    Pace::Realtime
}

impl CycleConfig {
    /// The period in seconds.
    pub fn period_s(&self) -> f64 {
        f64::from(self.period_us) * 1e-6
    }
}

/// `[controller]`: a partition to design for, or explicit gains.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControllerConfig {
    /// Design the gains at start-up for this partition (`BM-low`, `BM-high`, `CM-low`,
    /// `CM-high`).
    pub design: Option<Partition>,
    /// Use the discrete, delay-aware design instead of the continuous one.
    #[serde(default)]
    pub discrete: bool,
    /// Diagonal of Q on (q_M, qdot_M, q_I) (default: the paper's 100, 2.5, 100).
    #[serde(default = "default_q")]
    pub q: [f64; 3],
    /// Torque weight r (default 1).
    #[serde(default = "default_r")]
    pub r: f64,
    /// Explicit gains instead of a design.
    pub gains: Option<Gains>,
}

fn default_q() -> [f64; 3] {
    [100.0, 2.5, 100.0]
}
fn default_r() -> f64 {
    1.0
}

impl ControllerConfig {
    /// The weights.
    pub fn weights(&self) -> Weights {
        Weights::diagonal(self.q, self.r)
    }
}

/// The kind of reference.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ReferenceKind {
    /// A step to `target_rad` at `start_s` (the paper's experiments).
    Step,
    /// A ramp from 0 at `start_s` towards `target_rad` at `rate_rad_per_s`.
    Ramp,
}

/// `[reference]`: the motor position reference q_Mref.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ReferenceConfig {
    /// Step or ramp.
    pub kind: ReferenceKind,
    /// Final value \[rad\] (paper: 1).
    pub target_rad: f64,
    /// When it starts \[s\].
    pub start_s: f64,
    /// Ramp rate \[rad/s\] (ramps only).
    pub rate_rad_per_s: f64,
}

impl Default for ReferenceConfig {
    fn default() -> Self {
        Self {
            kind: ReferenceKind::Step,
            target_rad: 1.0,
            start_s: 0.0,
            rate_rad_per_s: 1.0,
        }
    }
}

/// `[run]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunConfig {
    /// Duration of a run \[s\] (paper: 10); `"inf"`: until a signal or a fault.
    #[serde(with = "plant_model::params::maybe_infinite")]
    pub duration_s: f64,
}

impl Default for RunConfig {
    fn default() -> Self {
        Self { duration_s: 10.0 }
    }
}

/// Why a config could not be used. Each names the file.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("cannot read config {}: {source}", path.display())]
    Read {
        /// The file.
        path: PathBuf,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// Not valid TOML for this format (unknown key, wrong type, missing required key).
    #[error("config {}: {message}", path.display())]
    Parse {
        /// The file.
        path: PathBuf,
        /// The parser's message, which names the key and the line.
        message: String,
    },
    /// A value out of range.
    #[error("config {}: {message}", path.display())]
    Invalid {
        /// The file.
        path: PathBuf,
        /// `section.key = value: reason`.
        message: String,
    },
}

impl Config {
    /// Reads, parses and validates a config file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_owned(),
            source,
        })?;
        Self::from_text(path, &text)
    }

    /// [`Config::load`] of `text` as if read from `path` (its EDS is found relative to
    /// it; errors name it).
    pub fn from_text(path: &Path, text: &str) -> Result<Self, ConfigError> {
        Self::parse(text)
            .map_err(|e| e.at(path))
            .and_then(|config| config.with_file_checks(path))
    }

    /// [`Config::from_text`] of a TOML table already parsed: what a sweep's points are,
    /// without writing each one out as text and reading it back.
    pub fn from_table(path: &Path, table: toml::Table) -> Result<Self, ConfigError> {
        Self::parse_table(table)
            .map_err(|e| e.at(path))
            .and_then(|config| config.with_file_checks(path))
    }

    /// What needs the file's place: the embedded emulator's EDS, found relative to it,
    /// and `[emulator.values]` against the embedded drive's dictionary.
    fn with_file_checks(mut self, path: &Path) -> Result<Self, ConfigError> {
        // The embedded emulator's EDS, relative to the config file.
        let base = path.parent().map(Path::to_path_buf).unwrap_or_default();
        let warnings = self
            .emulator
            .load_eds(&base)
            .map_err(|message| ConfigError::Invalid {
                path: path.to_owned(),
                message,
            })?;
        for w in warnings {
            tracing::warn!("{w}");
        }
        // `[emulator.values]` against the embedded drive's dictionary (built-in or EDS).
        if let Ok(node) = can_protocol::NodeId::new(self.drive.node_id) {
            let (_, report) = plant_emulator::drive::objects::build(
                node,
                &self.drive,
                self.cycle.period_us,
                &self.emulator,
            );
            if let Some(message) = report.bad_values.into_iter().next() {
                return Err(ConfigError::Invalid {
                    path: path.to_owned(),
                    message,
                });
            }
        }
        Ok(self)
    }

    /// Parses and validates config text.
    pub fn parse(text: &str) -> Result<Self, ParseError> {
        let mut config: Config = toml::from_str(text)
            .map_err(|e| ParseError::Toml(e.to_string().trim_end().to_owned()))?;
        if let Ok(table) = text.parse::<toml::Table>() {
            config.drive_keys = drive_keys(&table);
        }
        config.validate().map_err(ParseError::Invalid)?;
        Ok(config)
    }

    /// [`Config::parse`] of a parsed table.
    pub fn parse_table(table: toml::Table) -> Result<Self, ParseError> {
        let keys = drive_keys(&table);
        let mut config: Config = table
            .try_into()
            .map_err(|e: toml::de::Error| ParseError::Toml(e.to_string().trim_end().to_owned()))?;
        config.drive_keys = keys;
        config.validate().map_err(ParseError::Invalid)?;
        Ok(config)
    }

    /// Checks every value; the message names `section.key` and the value.
    pub fn validate(&self) -> Result<(), String> {
        self.plant.validate().map_err(|e| e.to_string())?;
        self.drive.validate().map_err(|e| e.to_string())?;
        self.emulator.validate()?;
        if self.cycle.period_us == 0 {
            return Err("cycle.period_us = 0: must be positive".into());
        }
        self.logging.rotation()?;
        self.validate_cycle()?;
        self.limits.validate()?;
        self.validate_bus()?;
        self.controller.validate()?;
        self.reference.validate()?;
        if self.run.duration_s.is_nan() || self.run.duration_s <= 0.0 {
            return Err(format!(
                "run.duration_s = {}: must be positive (or \"inf\")",
                self.run.duration_s
            ));
        }
        Ok(())
    }

    /// `[cycle]` beside the host and the bus: CPUs, priority, lockstep without an
    /// interface, the feedback window.
    fn validate_cycle(&self) -> Result<(), String> {
        for (key, cpu) in [("cpu", self.cycle.cpu), ("drive_cpu", self.cycle.drive_cpu)] {
            let n = std::thread::available_parallelism().map_or(1, |n| n.get());
            if let Some(c) = cpu
                && c >= n
            {
                return Err(format!(
                    "cycle.{key} = {c}: this machine has CPUs 0..={}",
                    n - 1
                ));
            }
        }
        if let Some(p) = self.cycle.priority
            && !(1..=99).contains(&p)
        {
            return Err(format!(
                "cycle.priority = {p}: SCHED_FIFO priorities are 1..=99"
            ));
        }
        if self.cycle.pace == Pace::Lockstep && self.bus.iface.is_some() {
            return Err(format!(
                "cycle.pace = \"lockstep\" runs the embedded emulated drive: remove bus.iface = {:?}",
                self.bus.iface.as_deref().unwrap_or_default()
            ));
        }
        if self.cycle.feedback_timeout_us == Some(0) {
            return Err("cycle.feedback_timeout_us = 0: must be positive".into());
        }
        Ok(())
    }

    /// `[bus]`: the daemon's node-ID and the bit rate.
    fn validate_bus(&self) -> Result<(), String> {
        if !(1..=127).contains(&self.bus.master_node_id)
            || self.bus.master_node_id == self.drive.node_id
        {
            return Err(format!(
                "bus.master_node_id = {}: must be 1..=127 and not the drive's node id",
                self.bus.master_node_id
            ));
        }
        if self.bus.bitrate == 0 {
            return Err("bus.bitrate = 0: must be positive".into());
        }
        Ok(())
    }
}

impl LimitsConfig {
    /// Every limit positive (and finite).
    fn validate(&self) -> Result<(), String> {
        let l = self;
        for (key, v) in [
            ("max_position_rad", l.max_position_rad),
            ("max_velocity_rad_per_s", l.max_velocity_rad_per_s),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("limits.{key} = {v}: must be positive"));
            }
        }
        if let Some(t) = l.torque_limit_nm
            && !(t.is_finite() && t > 0.0)
        {
            return Err(format!("limits.torque_limit_nm = {t}: must be positive"));
        }
        for (key, v) in [
            (
                "max_missed_feedback",
                l.max_missed_feedback.unwrap_or(MAX_MISSED_FEEDBACK),
            ),
            ("drive_heartbeat_ms", l.drive_heartbeat_ms.into()),
            ("master_heartbeat_ms", l.master_heartbeat_ms.into()),
            ("bringup_timeout_ms", l.bringup_timeout_ms),
            ("mode_switch_timeout_ms", l.mode_switch_timeout_ms),
            ("sdo_timeout_ms", l.sdo_timeout_ms),
            ("stop_timeout_ms", l.stop_timeout_ms),
            ("max_tx_queue_full", l.max_tx_queue_full),
        ] {
            if v == 0 {
                return Err(format!("limits.{key} = 0: must be positive"));
            }
        }
        Ok(())
    }
}

impl ControllerConfig {
    /// A design or gains (not both), finite gains, a positive Q and r.
    fn validate(&self) -> Result<(), String> {
        let c = self;
        match (c.design, &c.gains) {
            (None, None) => return Err("controller: give `design = \"<partition>\"` or a `[controller.gains]` table (kp, kv, ki)".into()),
            (Some(p), Some(_)) => return Err(format!("controller: both `design = \"{p}\"` and `[controller.gains]` are given; use one")),
            _ => {}
        }
        if let Some(g) = &c.gains {
            for (key, v) in [("kp", g.kp), ("kv", g.kv), ("ki", g.ki), ("ku", g.ku)] {
                if !v.is_finite() {
                    return Err(format!("controller.gains.{key} = {v}: must be finite"));
                }
            }
        }
        for (i, q) in c.q.iter().enumerate() {
            if !(q.is_finite() && *q > 0.0) {
                return Err(format!(
                    "controller.q[{i}] = {q}: the diagonal of Q must be positive"
                ));
            }
        }
        if !(c.r.is_finite() && c.r > 0.0) {
            return Err(format!("controller.r = {}: must be positive", c.r));
        }
        Ok(())
    }
}

impl ReferenceConfig {
    /// A finite target and start, a positive ramp rate.
    fn validate(&self) -> Result<(), String> {
        let r = self;
        if !r.target_rad.is_finite() || !r.start_s.is_finite() || r.start_s < 0.0 {
            return Err(format!(
                "reference: target_rad = {}, start_s = {}: must be finite, start_s >= 0",
                r.target_rad, r.start_s
            ));
        }
        if r.kind == ReferenceKind::Ramp
            && !(r.rate_rad_per_s.is_finite() && r.rate_rad_per_s > 0.0)
        {
            return Err(format!(
                "reference.rate_rad_per_s = {}: must be positive for a ramp",
                r.rate_rad_per_s
            ));
        }
        Ok(())
    }
}

/// [`Config::parse`]'s error, before a path is attached.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum ParseError {
    /// TOML or schema error.
    Toml(String),
    /// Out-of-range value.
    Invalid(String),
}

impl ParseError {
    /// The error of the config file at `path`.
    fn at(self, path: &Path) -> ConfigError {
        let path = path.to_owned();
        match self {
            ParseError::Toml(message) => ConfigError::Parse { path, message },
            ParseError::Invalid(message) => ConfigError::Invalid { path, message },
        }
    }
}

/// The keys given in `[drive]` (the drive plan tells what was set from what was not).
fn drive_keys(table: &toml::Table) -> std::collections::BTreeSet<String> {
    table
        .get("drive")
        .and_then(toml::Value::as_table)
        .map(|drive| drive.keys().cloned().collect())
        .unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;
    use plant_emulator::EmulatorFile;

    const MINIMAL: &str = "[cycle]\nperiod_us = 1000\n[controller]\ndesign = \"CM-low\"\n";

    #[test]
    fn the_miss_limit_is_a_real_drives_on_a_bus_and_the_emulated_drives_own_embedded() {
        let c = Config::parse(MINIMAL).unwrap();
        assert_eq!(c.limits.max_missed(None), 5);
        // The embedded drive rides out as many periods as its SYNC-loss window.
        assert_eq!(c.limits.max_missed(Some(500)), 500);
        let c = Config::parse(&format!("{MINIMAL}[limits]\nmax_missed_feedback = 7\n")).unwrap();
        assert_eq!(c.limits.max_missed(None), 7);
        assert_eq!(c.limits.max_missed(Some(500)), 7);
        let e =
            Config::parse(&format!("{MINIMAL}[limits]\nmax_missed_feedback = 0\n")).unwrap_err();
        assert!(
            format!("{e:?}").contains("limits.max_missed_feedback = 0"),
            "{e:?}"
        );
    }

    #[test]
    fn minimal_config_gets_the_paper_defaults() {
        let c = Config::parse(MINIMAL).unwrap();
        assert_eq!(c.plant, PlantParams::paper());
        assert_eq!(c.controller.weights(), Weights::paper());
        assert_eq!(c.reference.target_rad, 1.0);
        assert_eq!(c.cycle.pace, Pace::Realtime);
    }

    #[test]
    fn unknown_keys_are_named() {
        let e = Config::parse(&format!("{MINIMAL}colour = 3\n")).unwrap_err();
        assert!(
            matches!(&e, ParseError::Toml(m) if m.contains("colour")),
            "{e:?}"
        );
        let e = Config::parse(&MINIMAL.replace("period_us", "perod_us")).unwrap_err();
        assert!(
            matches!(&e, ParseError::Toml(m) if m.contains("perod_us")),
            "{e:?}"
        );
        let e = Config::parse(&format!("{MINIMAL}[plant]\nj_m = 0.01\n")).unwrap_err();
        assert!(
            matches!(&e, ParseError::Toml(m) if m.contains("j_m")),
            "{e:?}"
        );
    }

    /// Every table of a config refuses a key it does not know, naming it: the tables of a
    /// config that has them all (explicit gains, the emulator's, the limits', ...), each
    /// given one stray key in turn.
    #[test]
    fn every_table_names_a_key_it_does_not_know() {
        // Every key of `[cycle]` set, the optional ones too (the emulator keeps its own list
        // of them).
        let full = format!(
            "{}\n[controller.gains]\nkp = 1.0\nkv = 1.0\nki = 1.0\n",
            MINIMAL.replace("design = \"CM-low\"\n", "").replace(
                "period_us = 1000\n",
                "period_us = 1000\nfeedback_timeout_us = 800\npriority = 80\ncpu = 1\n\
                 drive_cpu = 0\ncpu_dma_latency_us = 0\n"
            )
        );
        let cfg = Config::parse(&full).unwrap();
        let table = toml::Table::try_from(&cfg).unwrap();
        let cycle = table["cycle"].as_table().unwrap();
        let unset: Vec<&String> = cycle
            .keys()
            .filter(|k| !full.contains(&format!("{k} =")))
            .collect();
        assert!(
            unset
                .iter()
                .all(|k| ["pace", "sync_producer", "lock_memory"].contains(&k.as_str())),
            "{unset:?}"
        );
        // The emulated drive reads the same file: it takes the daemon's whole config...
        let emulator = |t: &toml::Table| EmulatorFile::parse(&toml::to_string(t).unwrap());
        emulator(&table).unwrap();
        fn tables(t: &toml::Table, at: &str, out: &mut Vec<String>) {
            out.push(at.to_owned());
            for (k, v) in t {
                if let toml::Value::Table(inner) = v {
                    let path = if at.is_empty() {
                        k.clone()
                    } else {
                        format!("{at}.{k}")
                    };
                    tables(inner, &path, out);
                }
            }
        }
        let mut paths = Vec::new();
        tables(&table, "", &mut paths);
        // The full config with `stray_key = 1` in the table at `at` ("" the top).
        let with_stray = |at: &str| {
            let mut t = table.clone();
            let mut inner = &mut t;
            for part in at.split('.').filter(|p| !p.is_empty()) {
                inner = inner
                    .get_mut(part)
                    .and_then(toml::Value::as_table_mut)
                    .unwrap();
            }
            inner.insert("stray_key".into(), toml::Value::Integer(1));
            t
        };
        // The sections a controls engineer writes, at least.
        for must in [
            "plant",
            "drive",
            "emulator.faults",
            "emulator.quirks",
            "controller.gains",
            "limits",
            "logging",
        ] {
            assert!(paths.iter().any(|p| p == must), "{must} not in {paths:?}");
        }
        let lenient: Vec<String> = paths
            .iter()
            // Object indices, not field names: checked against the dictionary.
            .filter(|at| *at != "emulator.values")
            .filter(|at| {
                !matches!(
                    Config::parse(&toml::to_string(&with_stray(at)).unwrap()),
                    Err(ParseError::Toml(m)) if m.contains("stray_key")
                )
            })
            .cloned()
            .collect();
        assert!(
            lenient.is_empty(),
            "tables that took an unknown key: {lenient:?}"
        );
        // ...and refuses a stray key in every table it reads (the daemon's own sections but
        // `[cycle]` it accepts by name and leaves to the daemon).
        let daemons = ["controller", "reference", "run", "limits", "bus"];
        let lenient: Vec<&String> = paths
            .iter()
            .filter(|at| *at != "emulator.values")
            .filter(|at| !daemons.iter().any(|d| at.split('.').next() == Some(d)))
            .filter(|at| !matches!(emulator(&with_stray(at)), Err(m) if m.contains("stray_key")))
            .collect();
        assert!(
            lenient.is_empty(),
            "tables the emulator took an unknown key in: {lenient:?}"
        );
    }

    #[test]
    fn missing_and_out_of_range_values_are_named() {
        let e = Config::parse("[controller]\ndesign = \"CM-low\"\n").unwrap_err();
        assert!(
            matches!(&e, ParseError::Toml(m) if m.contains("cycle")),
            "{e:?}"
        );
        let e = Config::parse("[cycle]\nperiod_us = 1000\n[controller]\n").unwrap_err();
        assert!(
            matches!(&e, ParseError::Invalid(m) if m.contains("controller")),
            "{e:?}"
        );
        let e = Config::parse(&MINIMAL.replace("1000", "0")).unwrap_err();
        assert_eq!(
            e,
            ParseError::Invalid("cycle.period_us = 0: must be positive".into())
        );
        let e = Config::parse(&format!("{MINIMAL}[plant]\nj_m_kgm2 = -0.01\n")).unwrap_err();
        assert!(
            matches!(&e, ParseError::Invalid(m) if m.starts_with("plant.j_m_kgm2 = -0.01")),
            "{e:?}"
        );
        let e = Config::parse(&format!("{MINIMAL}[drive]\nnode_id = 200\n")).unwrap_err();
        assert!(
            matches!(&e, ParseError::Invalid(m) if m.starts_with("drive.node_id = 200")),
            "{e:?}"
        );
        let e = Config::parse(&MINIMAL.replace("CM-low", "XM-low")).unwrap_err();
        assert!(
            matches!(&e, ParseError::Toml(m) if m.contains("XM-low")),
            "{e:?}"
        );
        let e = Config::parse(&format!("{MINIMAL}[logging]\ncompression = \"zip\"\n")).unwrap_err();
        assert!(
            matches!(&e, ParseError::Toml(m) if m.contains("compression") && m.contains("`zip`") && m.contains("`none`")),
            "{e:?}"
        );
    }

    #[test]
    fn explicit_gains() {
        let c = Config::parse(
            "[cycle]\nperiod_us = 1000\n[controller.gains]\nkp = 17.36\nkv = 19.98\nki = 10\n",
        )
        .unwrap();
        assert_eq!(
            c.controller.gains,
            Some(Gains {
                kp: 17.36,
                kv: 19.98,
                ki: 10.0,
                ku: 0.0
            })
        );
    }

    #[test]
    fn a_parsed_table_gives_the_config_its_text_gives() {
        // Every shipped config, read as text and as the table a sweep edits; and an error
        // read either way names the key.
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs");
        let mut n = 0;
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_none_or(|e| e != "toml") {
                continue;
            }
            let text = std::fs::read_to_string(&path).unwrap();
            let table: toml::Table = text.parse().unwrap();
            let (a, b) = (
                Config::from_text(&path, &text).unwrap(),
                Config::from_table(&path, table).unwrap(),
            );
            assert_eq!(a, b, "{}", path.display());
            assert!(!a.drive_keys.is_empty() || !text.contains("[drive]"));
            n += 1;
        }
        assert!(n >= 5, "{n} configs in {}", dir.display());
        let bad: toml::Table = format!("{MINIMAL}[cycle.x]\ncolour = 3\n").parse().unwrap();
        let e = Config::parse_table(bad).unwrap_err();
        assert!(
            matches!(&e, ParseError::Toml(m) if m.contains("`x`")),
            "{e:?}"
        );
        let mut t: toml::Table = MINIMAL.parse().unwrap();
        t["cycle"]["period_us"] = toml::Value::Integer(0);
        let e = Config::parse_table(t).unwrap_err();
        assert!(
            matches!(&e, ParseError::Invalid(m) if m.contains("cycle.period_us")),
            "{e:?}"
        );
    }
}
