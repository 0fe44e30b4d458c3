#![deny(missing_docs)]
//! The seed paper's plant, used by the controller design and by the emulated drive: the
//! parameters, the partitions and their linear submodels (seed eqs. 5-14), and the physics
//! of the geared load (Stribeck friction with stiction, inertia-driven backlash, plastic
//! impact) with time as an argument. No clock, no I/O.
//!
//! ```
//! use plant_model::physics::{EventKind, IntegratorConfig, LoadFriction, Plant};
//! use plant_model::{BacklashMode, PlantParams};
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

pub mod params;
pub mod physics;

pub use params::{
    BacklashMode, LinearisedFriction, Partition, PlantParams, Submodel, VelocityRegime,
};
