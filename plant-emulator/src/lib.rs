#![deny(missing_docs)]
//! The emulated CiA 402 drive: the seed paper's geared load (inertia-driven backlash,
//! Stribeck friction with stiction) behind a CANopen slave.
//!
//! The plant itself (its parameters and physics) is `plant-model`'s; this crate is the
//! drive around it.

pub mod drive;
pub use can_protocol::drive_config;
pub mod emulator_config;
pub mod lockstep;
pub mod record;
pub mod runner;

pub use can_protocol::drive_config::{DriveConfig, DriveConfigError};
pub use drive::{Drive, DriveStats, Record, SyncSample};
pub use emulator_config::{Clock, EmulatorConfig, EmulatorFile, FaultInjection, Quirks, UnderHalt};
pub use plant_model::{
    BacklashMode, LinearisedFriction, Partition, PlantParams, Submodel, VelocityRegime,
};
pub use plant_model::{params, physics};
