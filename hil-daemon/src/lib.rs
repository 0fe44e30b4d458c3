#![deny(missing_docs)]
//! hil-daemon: LQ design and stability analysis, the fixed-rate controller, the CiA 402
//! drive master, MCAP logging and analysis.
//!
//! The paper's experiment 2 design, and what the sampled loop makes of it:
//!
//! ```
//! use hil_daemon::design::{design_continuous, report, Weights};
//! use plant_model::{Partition, PlantParams};
//!
//! let plant = PlantParams::paper();
//! let d = design_continuous(&plant, Partition::ContactLow, &Weights::paper(), 1e-3).unwrap();
//! assert!((d.gains.kp - 17.36).abs() < 0.01 && (d.gains.kv - 19.98).abs() < 0.01); // eq. (28)
//! let r = report(&plant, &d);
//! let bm_high = r.stability.iter().find(|row| row.partition == Partition::BacklashHigh).unwrap();
//! assert!(bm_high.continuous_stable && !bm_high.discrete_stable); // the PDO delay at 1 kHz
//! ```

pub mod check;
pub mod config;
pub mod controller;
pub mod cycle;
pub use control_design as design;
pub mod drive_plan;
pub mod log;
pub mod master;
pub mod probe;
pub mod rt_check;
pub mod run;

pub use config::Config;
