#![deny(missing_docs)]
//! hil-daemon: LQ design and stability analysis, the fixed-rate controller, the CiA 402
//! drive master, MCAP logging and analysis.

pub mod config;
pub mod controller;
pub mod cycle;
pub mod design;
pub mod log;
pub mod master;
pub mod run;

pub use config::Config;
