#![deny(missing_docs)]
//! The emulated CiA 402 drive: the seed paper's geared load (inertia-driven backlash,
//! Stribeck friction with stiction) behind a CANopen slave.

pub mod drive;
pub mod drive_config;
pub mod emulator_config;
pub mod mcap_log;
pub mod params;
pub mod physics;
pub mod runner;

pub use drive::{Drive, DriveStats, Record, SyncSample};
pub use drive_config::{DriveConfig, DriveConfigError};
pub use emulator_config::{Clock, EmulatorConfig, EmulatorFile, FaultInjection};
pub use params::{
    BacklashMode, LinearisedFriction, Partition, PlantParams, Submodel, VelocityRegime,
};
