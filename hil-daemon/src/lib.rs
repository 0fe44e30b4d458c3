#![deny(missing_docs)]
//! hil-daemon: LQ design and stability analysis, the fixed-rate controller, the CiA 402
//! drive master, MCAP logging and analysis.

pub mod config;
pub mod design;

pub use config::Config;
