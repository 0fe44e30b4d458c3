#![deny(missing_docs)]
//! The offline workbench: what is done with runs after (or instead of) the real-time path.
//! `analyze` (figures of merit, limit cycles, the run's class), `plot` (the paper-style
//! figure), `export` (CSV with SI units), `sweep` (a grid of configs run in lockstep,
//! classified, with the class map). Apart from `hil-daemon`'s library so that the path that
//! runs a drive links no plotting, thread pool, progress bars or CSV; the `hil-daemon`
//! binary (`hil-cli`) serves both.

pub mod analyze;
pub mod export;
pub mod plot;
pub mod sweep;
