#![deny(missing_docs)]
//! The emulated CiA 402 drive: the seed paper's geared load (inertia-driven backlash,
//! Stribeck friction with stiction) behind a CANopen slave.
//!
//! The physics alone, with time as an argument:
//!
//! ```
//! use plant_emulator::physics::{EventKind, IntegratorConfig, LoadFriction, Plant};
//! use plant_emulator::{BacklashMode, PlantParams};
//!
//! let p = PlantParams::paper();
//! let mut plant = Plant::new(p, LoadFriction::default(), IntegratorConfig::default());
//! plant.set_torque(1.4); // below F_S = 1.5 Nm: stiction holds
//! plant.advance_to(0.5);
//! assert!(plant.truth().stuck && plant.truth().q_m == 0.0);
//! plant.set_torque(2.0); // breaks away, crosses beta, hits the load
//! plant.advance_to(0.5 + 0.05);
//! let kinds: Vec<EventKind> = plant.events().iter().map(|e| e.kind).collect();
//! assert_eq!(kinds[..2], [EventKind::Breakaway, EventKind::Impact]);
//! assert_eq!(plant.truth().mode, BacklashMode::Contact);
//! ```

pub mod drive;
pub use can_protocol::drive_config;
pub mod emulator_config;
pub mod lockstep;
pub mod params;
pub mod physics;
pub mod record;
pub mod runner;

pub use can_protocol::drive_config::{DriveConfig, DriveConfigError};
pub use drive::{Drive, DriveStats, Record, SyncSample};
pub use emulator_config::{Clock, EmulatorConfig, EmulatorFile, FaultInjection, Quirks, UnderHalt};
pub use params::{
    BacklashMode, LinearisedFriction, Partition, PlantParams, Submodel, VelocityRegime,
};
