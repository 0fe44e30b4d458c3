#![deny(missing_docs)]
//! LQ design and hybrid stability analysis (seed sections 2-3), plus what a sampled CAN
//! loop needs: zero-order hold, the one-period PDO delay, and a delay-aware discrete design.
//!
//! Independent of the bus and of the emulator: `hil-daemon design` runs it before anything
//! touches a drive, on the plant model of `plant-model`.

#[cfg(feature = "lmi")]
pub mod certify;
#[cfg(feature = "lmi")]
pub mod lmi;
pub mod lq;
pub mod report;
pub mod riccati;
#[cfg(feature = "lmi")]
pub mod synthesize;

pub use lq::{Design, DesignError, DesignKind, Gains, Weights, design_continuous, design_discrete};
pub use report::{Report, StabilityRow, render, report, report_gains};
